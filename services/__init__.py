"""The cell's daemons (vision, planner, controller) and the whole-cell launcher.
Services import protocol/ and cell/, never each other and never sim/."""
