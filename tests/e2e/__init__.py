"""End-to-end tests: the backend and the controller as separate processes."""
