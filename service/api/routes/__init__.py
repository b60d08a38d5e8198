"""One router per resource (health, streams, metrics)."""
