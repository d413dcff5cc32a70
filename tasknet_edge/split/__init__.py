"""Cutting a task network into a robot prefix and a server suffix, and what each cut costs in MACs."""
