"""Faults the emulator injects: the scenario (what, when: :mod:`~plant_emulator.faults.scenario`) and the
injector that applies it to the physics and the frames (:mod:`~plant_emulator.faults.injector`)."""
from plant_emulator.faults.injector import FaultInjector
from plant_emulator.faults.scenario import FAULTS, FaultEntry, Scenario, configured_scenario, load_scenario, parse_scenario

__all__ = ["FAULTS", "FaultEntry", "FaultInjector", "Scenario", "configured_scenario", "load_scenario", "parse_scenario"]
