"""The Dreamer learner: world model, actor-critic in imagination, Plan2Explore (issue 3).
It reads batches only through `replay_server.client.ReplayClient`."""
