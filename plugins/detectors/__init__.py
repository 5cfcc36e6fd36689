"""2D detectors, registered by name through edge_register_detectors."""
