"""posekit's built-in plugins (registered in :mod:`posekit.plugins.builtin`)."""
