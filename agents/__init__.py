"""trailerflock.agents."""
