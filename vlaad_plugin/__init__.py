"""vlaad-plugin: collision-risk tokens for driving agents."""
