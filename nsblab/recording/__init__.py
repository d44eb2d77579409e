"""Mission recording (MCAP), replay on Zenoh, and the paper's figures from a recorded run."""
