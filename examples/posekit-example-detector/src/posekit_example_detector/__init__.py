"""An example third-party posekit detector plugin."""
