"""Built-in control laws besides the paper's LbCS (agents/controllers.py; docs/laws.md)."""
