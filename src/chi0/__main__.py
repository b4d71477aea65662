import sys

from chi0.cli.main import main

sys.exit(main())
