"""Device links (robot controller, rotary table, probe trigger) and their simulators."""
