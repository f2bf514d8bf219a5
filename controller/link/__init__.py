"""The robot link: typed messages (``messages``) shared with the backend, and the controller's
client, journal and session runner around the control loop."""
