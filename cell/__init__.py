"""binpick cell application: config, device interfaces, backends, run loop, MCAP recorder."""
