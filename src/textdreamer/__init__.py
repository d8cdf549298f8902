"""textdreamer: the Adaptive Text Dreamer (ATD) agent for Vision-and-Language Navigation.

Data flow: data (dataset root on disk) -> env (batched graph episodes) -> brains (Q-Former + frozen
LM) -> policy (graph transformer + SGCA + MCA) -> train (BC + PID) -> eval -> report.
"""

__version__ = "0.1.0"
