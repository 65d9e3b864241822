import sys

from cdpr_hil.rig_sim.cli import main

sys.exit(main())
