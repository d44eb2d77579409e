"""Virtual hardware: the world, the serial-protocol emulator, virtual cameras, fault injection."""
