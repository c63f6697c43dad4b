"""A batched MJX tabletop manipulation benchmark with language-instructed tasks."""
