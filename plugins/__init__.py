"""Built-in processing and output plugins (strategies, detectors, sinks), found via pluggy."""
