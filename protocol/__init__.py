"""trailerflock.protocol."""
