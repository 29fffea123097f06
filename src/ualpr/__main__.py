import sys

from ualpr.cli import main

sys.exit(main())
