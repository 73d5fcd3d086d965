"""Sources of scans and odometry: the simulated PLS, and (later issues) the telegram protocol,
the serial driver, the pty emulator and log readers."""
