"""The live system: node processes, the lab daemon and the emulated demo."""
