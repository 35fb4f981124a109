"""The closed loop around the merge planner: scenarios, the worlds (replay, SUMO), the EV's perception
and forecasters, its motion, the loop writing a scenario log, and the metrics computed from that log.

One step: world -> perception -> forecaster -> :class:`~povl.plan.MergePlanner` -> EV motion -> world.
"""
