"""The ``twinsync`` command: its entry point, shared argument types and progress display."""
