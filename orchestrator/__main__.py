import sys

from dbmc_cli.main import main

sys.exit(main(["launch", *sys.argv[1:]]))
