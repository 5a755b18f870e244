"""Ray actor workers that step environments and push whole episodes to the replay server
(issue 4). They talk to it only through `replay_server.client.ReplayClient`."""
