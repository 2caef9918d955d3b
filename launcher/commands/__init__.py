"""The `aid` command's families: flags checked into configs."""
