"""Independent reference implementations the tests compare moss against (no moss imports)."""
