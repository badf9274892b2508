"""Learned models and planners (action proposal model, video predictor, CEM planner): later issues."""
