"""`aid train dppo`: DPPO on the diffusion policy, its workers and state."""
