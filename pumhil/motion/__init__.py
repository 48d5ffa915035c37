"""References and their measures: trajectories, the lead-in move, the paper's eq (33) metrics.
Pure functions and data; imported by the real-time path and the offline tools alike."""
