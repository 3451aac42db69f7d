"""The OS processes of a multi-process run: the world process, the recorder, the router, and the launcher
that starts them, watches them and ends them."""
