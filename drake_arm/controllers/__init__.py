"""Controllers for the arm: the paper's PID baseline and the NMPC."""
