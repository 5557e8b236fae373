"""MPPI planner over a learned particle world model: costs, closed loop, HTTP API, service."""
