"""Controllers for the arm: PID and NMPC (LeafSystems) and the NMPC's solver backends."""
