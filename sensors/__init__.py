"""Sources of scans and odometry, simulated, live and logged.

- Simulation: ray casting of wall worlds (``raycast``), the PLS range error model
  (``pls_model``) and quantizer (``quantizer``), the simulated scanner (``simulated_pls``) and
  differential-drive odometry with systematic and random errors (``odometry``).
- The SICK PLS / LMS serial link: the telegram protocol as pure functions (``pls``), the
  pyserial driver (``pls_driver``) and an emulated scanner on a pseudo-terminal (``emulator``).
- Logs: recordings of live sessions (``recording``) and CARMEN text logs (``carmen``).
"""
