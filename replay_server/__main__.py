from replay_server.cli import main

main()
