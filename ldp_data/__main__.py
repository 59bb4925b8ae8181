from ldp_data.cli import main

main()
