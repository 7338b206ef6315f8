import sys

from trfcd.cli import main

sys.exit(main())
