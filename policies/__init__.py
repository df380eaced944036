"""JAX experts, gate and losses of MoRI."""
