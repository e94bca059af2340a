"""Stand-in hardware: processes that answer as the real devices would, so the product runs without them.

  drives.py   CiA 402 servo drives on a CAN bus (python -m emulators.drives), for the actuator
  shelf.py    the STM32 potentiometer shelf on a pty (python -m emulators.shelf), for the shelf service

They are not services: nothing here meets the product on the Zenoh bus except as a device would
(the CAN bus, a serial line). The launcher starts them where no real device is named.
"""
