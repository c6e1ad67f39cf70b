from pgflow_cli.cli import main

main()
