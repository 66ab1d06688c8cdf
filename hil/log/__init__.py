"""Session logs in MCAP: fixed-size records per cycle, written by a logger process."""
