import sys

from indoornav.cli import main

sys.exit(main())
