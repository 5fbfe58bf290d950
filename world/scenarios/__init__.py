"""trailerflock.world.scenarios."""
