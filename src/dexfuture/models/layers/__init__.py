"""Small reusable layers (attention blocks)."""
