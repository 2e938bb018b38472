import sys

from taichigran.cli import main

sys.exit(main())
