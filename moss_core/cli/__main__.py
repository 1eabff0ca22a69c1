from moss_core.cli.app import main

main()
