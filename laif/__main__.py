import sys

from laif.cli import main

sys.exit(main())
