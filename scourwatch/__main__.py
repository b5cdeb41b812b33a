from scourwatch.cli import main

main()
