"""cellup service."""
