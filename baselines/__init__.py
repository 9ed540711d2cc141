"""Non-learned forecasters (static, constant velocity) over V4CForecast-v0 observations."""
