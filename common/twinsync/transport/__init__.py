"""The I/O wing for Zenoh: session configuration, the secure deployment, subscriber inboxes, scheduling."""
