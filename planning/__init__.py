"""binpick planning."""
