"""Output encoders: NMEA 0183 sentences, MAVLink messages, JSON (pure functions, no I/O)."""
