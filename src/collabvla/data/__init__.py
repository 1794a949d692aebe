"""Training data: LeRobot v3 episodes, multimodal goals, Context Reflection (paper Sec. 3.2)."""
