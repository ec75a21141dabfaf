"""Driving on the map: pure pursuit on a centreline (`pure_pursuit`) and on SLAM's map
(`map_pursuit`, the classical driver and the policies' planner), the speed envelopes the planners
and policies drive under (`envelope`), acceleration to torque or brake (`longitudinal`), polyline
helpers (`polyline`) and a minimum-curvature racing line (`racing_line`).
"""
