"""The simulated world: RM-501 plant, bench and obstacles, overhead camera, scenarios."""
