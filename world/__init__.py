"""trailerflock.world."""
