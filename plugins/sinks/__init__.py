"""Output sinks: what leaves the appliance (NMEA 0183 over UDP, ...)."""
