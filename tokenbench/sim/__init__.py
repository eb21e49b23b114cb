"""The driving proxy on highway-env: scenarios, routes, sensors, expert, episodes (no models here).

    spec.py          rates, sensor shapes, waypoint format (the contract with every policy)
    route.py         Route / InstructionEvent;  tracks.py: the shipped route files (routes/*.toml)
    scenarios/       freeway (highway, merge, exit), intersection, roundabout on highway-env maps
    route_path.py    a route as an arc-length polyline; speed_profile.py: its free-flow speed
    world.py         one route's simulation (env + path + sensors + probe)
    rgb.py, bev.py   the two sensors;  probe.py: per-step metric facts
    instructions.py  bank, navigator, misleading commands;  notices.py: notice events
    policy.py        Observation, Policy protocol, straight / brake;  expert.py: the rule-based expert
    episode.py       run_route / run_track;  evaluate.py: repeated runs with a resumable record
    collect.py       expert data collection;  dataset.py: the on-disk episode format
    compat.py, vehicles.py, fast_network.py, predict.py: highway-env workarounds and helpers
"""
