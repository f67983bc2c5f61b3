"""Grading policies and learners (SnP, networks, BC, PPO, CURL, residual reward): issues #4 and #5."""
