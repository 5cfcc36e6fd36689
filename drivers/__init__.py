"""Hardware driver plugins, one package per device family."""
