"""Small reusable layers (attention blocks, ELU MLPs)."""
