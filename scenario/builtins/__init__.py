"""Built-in scenarios (package data): arrowhead, double_platoon, line, column."""
