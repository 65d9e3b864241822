"""cdpr-hil: real-time NMPC of a suspended cable-driven parallel robot, flown over CAN.

The physics lives in :mod:`cdpr_hil.model`; the controllers, the rig simulator and the tests are all
built from it.
"""

__version__ = "0.1.0"
