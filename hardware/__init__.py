"""Force/torque sensors, contact detection and arm adapters."""
