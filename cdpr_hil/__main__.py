import sys

from cdpr_hil.cli import main

sys.exit(main())
