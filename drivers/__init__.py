"""CAN buses, servo and IMU codecs (python-can). Knows nothing about controllers."""
