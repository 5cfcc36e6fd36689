"""Simulated sensors on their real wire protocols, rendering one scenario world.

``world`` (scenario models, kinematics, ground truth), ``raycast`` (geometry), ``clock``
(sim time), ``hesai_xt32`` and ``nmea_gnss`` (devices), ``runner`` (load and run a
scenario), ``plugin`` (hook registrations and ``edge simulate``).
"""
