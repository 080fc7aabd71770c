name: tcp_measurement
hidden: 128
speed_scale: 12.0
