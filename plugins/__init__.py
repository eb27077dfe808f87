"""Built-in planner plugins of scand, registered under the entry-point group ``scand.planners``."""
