"""Sources of scans and odometry: the simulated PLS, (later) the telegram protocol, driver, emulator and log readers."""
