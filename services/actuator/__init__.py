"""CAN actuator: a CANopen CiA 402 master streaming cyclic synchronous position set-points.

robot config (twin/robots/*.json) -> DriveMaster (master.py) over python-can; every set-point goes
through SetpointGuard (safety.py); the cycle loop and modes live in streaming.py; the
emulated drives (emulator.py) stand in for a robot on the `virtual` bus; cia402.py holds the
profile's statusword and EMCY facts both ends share; plan.py resamples plans to the cycle.
"""
