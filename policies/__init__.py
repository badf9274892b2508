"""Learned models and planners: the action proposal model, the video predictor, the CEM planner and the replanning agent."""
