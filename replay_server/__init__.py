"""The continual-dreamer replay service: a standalone gRPC server that decides which whole
episodes stay (admission) and how sequence batches are drawn (sampling).

It imports nothing from `actors` or `learner`; they, and other teams' agents, use
`replay_server.client.ReplayClient`.
"""
