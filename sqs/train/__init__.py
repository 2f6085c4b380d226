"""Training loops for Ray Train."""
