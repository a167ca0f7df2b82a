"""What every service runs on: the shell (``shell``: the one object a service uses) and its parts (``session``:
the Zenoh session and keys, ``peers``: liveliness, ``rejections``: what is refused and reported, ``shutdown``:
signals and exit codes), the launcher and its fork server, the router, credit and the live view."""
