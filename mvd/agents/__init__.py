"""mvd/agents."""
