import sys

from durablevs.cli.main import main

sys.exit(main())
