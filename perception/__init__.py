"""binpick perception."""
