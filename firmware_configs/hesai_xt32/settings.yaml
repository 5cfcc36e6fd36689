# Hesai PandarXT32: the settings we push over PTC (TCP 9347), named as the sensor's
# get_config_info reply names them. A key left out is left as the sensor has it.
#
#   python -m firmware_configs.hesai_xt32.push --host 192.168.1.201 \
#       firmware_configs/hesai_xt32/settings.yaml
#
spin_rate: 600                  # rpm: 600 (10 Hz) or 1200 (20 Hz); the driver's frame period
return_mode: dual               # last | strongest | dual (last + strongest) | first |
                                # first_last | first_strongest; dual doubles the packet rate
                                # and lets the last return see through spray
clock_source: gps               # gps: GPS/PPS into the interface box; ptp: IEEE 1588
dest_ipaddr: 255.255.255.255    # where the sensor sends: broadcast, or the boat computer
dest_lidar_udp_port: 2368       # the driver's `listen` port
dest_gps_udp_port: 10112        # the driver's `gps_listen` port (GPS/PPS status packets);
                                # not 10110, where the NMEA sink and plotters talk
sync: false                     # phase-lock the head's azimuth to the PPS edge ...
sync_angle: 0                   # ... at this azimuth (deg) when sync is true
standby_mode: false             # false: spinning and sending
