"""Human in the loop: the spacemouse channel, interventions and the simulated person."""
