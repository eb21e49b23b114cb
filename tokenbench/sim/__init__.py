"""The driving proxy on highway-env: scenarios, routes, sensors, expert, episodes (no models here)."""
