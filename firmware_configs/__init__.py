"""Settings pushed to the sensors, in each vendor's own format, and the tools that push them."""
