"""Protocol emulators of the cell's devices: the unmodified vendor SDK clients connect to them in tests."""
