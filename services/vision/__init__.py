"""vision service."""
