from cdreamer.cli import main

main()
