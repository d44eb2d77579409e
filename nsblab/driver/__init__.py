"""The host side of the robots: the serial transport (``link``), the robot client with timeouts,
retries and counters (``client``), the driver node, and the stop-only helper a supervisor uses."""
