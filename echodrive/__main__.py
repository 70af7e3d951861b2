import sys

from echodrive.cli import main

sys.exit(main())
