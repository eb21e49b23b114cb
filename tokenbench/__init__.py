"""tokenbench: a closed-loop driving benchmark for visual-token reducers in MLLMs.

Data flows one way, and the sub-packages follow it:

    sim (scenario -> sensors)  ->  model (encoder -> [reducers] -> projector -> LLM -> head)
    -> control (waypoints -> PID)  ->  metrics (DS / RC / IS)

`agent` is the only place that joins the simulator and the model; `cost` measures FLOPs, memory
and FPS; `train` trains the shared model; `run` evaluates a grid of cells and writes reports.
"""

__version__ = "0.1.0"
