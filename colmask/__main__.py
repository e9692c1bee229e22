import sys

from colmask.cli import main

sys.exit(main())
