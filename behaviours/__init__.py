"""binpick behaviours."""
