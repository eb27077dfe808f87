"""The daemon: the fixed-rate loop, its one-tick step, the safety governor, the Zenoh bus
and the wiring."""
