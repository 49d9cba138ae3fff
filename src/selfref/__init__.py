"""selfref."""
