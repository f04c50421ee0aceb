"""`td3lab compare --backend ray`: every run (or population) is one Ray task; its folder ends
up under --out, which only the driver writes. docs/ray.md describes the whole of it.

- `protocol`: the messages between the tasks, the hub and the driver, and their timings;
- `hub`: the actor next to the driver that holds the tasks' messages, fencing old attempts;
- `node`: a task's attempt on its node: fetch the folders, train, send back what changes;
- `sending`: a run folder on a node, and which of its files the driver does not have yet;
- `driver`: the driver's loop: submit, write what arrives, report, stop on Ctrl-C;
- `runs`: what the driver knows of each run, and the lines it prints about one;
- `launch`: the options, the connection to the cluster, the lock, then the loop.
"""

from td3lab.sweep.ray.driver import Sweep, interrupts_held
from td3lab.sweep.ray.launch import run

__all__ = ["Sweep", "interrupts_held", "run"]
