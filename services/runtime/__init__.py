"""What every service runs on: the shell (session, liveliness, rejections, shutdown), the launcher and
its fork server, the router, credit and the live view."""
