from dipa_cli.cli import main

main()
