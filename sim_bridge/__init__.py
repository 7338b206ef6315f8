"""sim_bridge: the full-vehicle simulator of trfcd and its bridge onto a CAN bus or into a candump log.

Public API: scenario.load_scenario / scenario_from_dict / list_scenarios, simulate.simulate / simulate_batch,
frames.iter_frames / samples / write_truth_csv, bridge.publish (asyncio). numba is imported only by
sim_bridge.dynamics (through sim_bridge.simulate), never by the daemon.
"""
