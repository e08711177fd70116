"""trackbench core: physics, control, profiles and the two-layer loop. Pure computation."""
