"""Two-stage training (paper Sec. 3.4)."""
