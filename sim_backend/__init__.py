"""binpick sim_backend."""
