"""What ``chatterfree COMMAND --help`` says: a description and examples for every subcommand.

:func:`describe` is applied to the parser once every subcommand is registered. A subcommand
without an entry in :data:`COMMANDS` is a gap the help test reports. Scenario arguments get
the list of built-in scenarios.
"""

from __future__ import annotations

import argparse
import textwrap
from importlib import resources
from typing import Any

__all__ = ["COMMANDS", "describe", "builtin_scenarios", "HelpFormatter"]

# command -> (description, examples); each example is a command line a user can paste.
COMMANDS: dict[str, tuple[str, tuple[str, ...]]] = {
    "run": ("Run a scenario and write summary.json, the figures and (cosim) the MCAP log run.mcap. The co-simulation "
            "(--engine cosim, the default) starts one OS process per robot, a world, a leader and a recorder over Zenoh; "
            "inproc and vectorized run the same controllers in one loop and give the same trajectory, bit for bit. "
            "Warnings (a robot the leader can never reach, implausible peak inputs) are printed and kept in the summary.",
            ("chatterfree run paper --out runs/paper",
             "chatterfree run paper-limits --engine vectorized --no-figures",
             "chatterfree run examples/event-triggered.toml --engine inproc",
             "chatterfree run paper --run demo --listen tcp/127.0.0.1:7447 --view")),
    "scenarios": ("List the built-in scenarios: robots, duration, tick length and a one-line description.",
                  ("chatterfree scenarios",)),
    "show": ("Print a scenario as TOML: the place to start your own (every key is documented in the README).",
             ("chatterfree show paper > mine.toml", "chatterfree show paper-limits")),
    "gains": ("The spectrum of M, the paper's gain conditions (eqs. 23-25) and predicted settling times, and who the "
              "leader cannot reach in each graph of the scenario. Eq. 23 and the bound (summary.json settling_bound) are "
              "of the continuous-time consensus loop; a sampled run converges linearly near zero instead, and its "
              "'sampled tail' (summary.json sampled_tail) is the time each decade of disagreement takes there, at the "
              "scenario's dt and discretisation (docs/paper.md, \"Gains and settling time\").",
              ("chatterfree gains paper", "chatterfree gains partition --settle 10 --json")),
    "summarize": ("Recompute summary.json from a co-simulation's MCAP log alone (the recorder computes the same).",
                  ("chatterfree summarize runs/paper/run.mcap", "chatterfree summarize runs/paper/run.mcap --out again.json")),
    "replay": ("Open a run log in the Rerun viewer, or write a recording headless with --save.",
               ("chatterfree replay runs/paper/run.mcap", "chatterfree replay runs/paper/run.mcap --save paper.rrd --camera fit")),
    "plot": ("Draw formation.png, inputs.png, error.png and safety.png from an MCAP log.",
             ("chatterfree plot runs/paper/run.mcap --out figures",)),
    "certs": ("Make the credentials of a secure run: a CA, one key and certificate per role, and the router's "
              "access-control rules (docs/security.md).",
              ("chatterfree certs paper --out certs --run demo --host 10.0.0.5",)),
    "delays": ("Formation error and settling time against a communication delay ([topology.delay]): the scenario run "
               "in process with each delay in ticks, a table and delay.png (docs/network.md).",
               ("chatterfree delays paper --ticks 0,1,2,5,10", "chatterfree delays paper --ticks 0,2,4 --model uniform --leader")),
    "resume": ("Continue a run whose world (or whole swarm) was killed, from the last complete tick of RUN_DIR/run.mcap: "
               "the cosim engine starts a fresh swarm that writes run-2.mcap, the inproc engine computes the rest here; both "
               "rewrite summary.json for the whole run and end on the uninterrupted trajectory (docs/faults.md).",
               ("chatterfree resume runs/paper", "chatterfree resume runs/paper --engine inproc")),
    "reproduce": ("Re-run a co-simulation in process from RUN_DIR/run.mcap, applying exactly what the log recorded: the link "
                  "state of every tick and each robot's outages (it stands still while out; a fresh controller at its "
                  "rejoin). Writes summary.json to --out (default RUN_DIR/reproduced); exit 0 if the trajectory hash equals "
                  "the run's, 3 if not, 2 for a log it cannot replay exactly (docs/faults.md).",
                  ("chatterfree reproduce runs/paper", "chatterfree reproduce runs/paper --out /tmp/again")),
    "chaos": ("Run a co-simulation under a seeded random fault schedule (written to DIR/chaos.json first): followers "
              "killed and replaced, processes stopped and continued below and above --deadline, links dropped and robots "
              "isolated, a duplicate controller, bursts of malformed samples. Then checks the invariants (the run ends and "
              "leaves nothing behind, the log is whole, every fault and nothing else is recorded, the exact replay gives "
              "the run's hash, the formation converges after the last fault) and prints a verdict; exit 0 only if all hold.",
              ("chatterfree chaos paper --duration 120 --seed 7", "chatterfree chaos paper --duration 60 --seed 1 --rate 6 --out /tmp/chaos")),
    "inject": ("Take links of a running swarm down: drop I-J, isolate I, or drop-leader I (also spelt drop_leader), "
               "from the next tick for --for seconds of sim time (default: to the end).",
               ("chatterfree inject --run demo --connect tcp/127.0.0.1:7447 drop 1-2 --for 5",
                "chatterfree inject --run demo --connect tcp/127.0.0.1:7447 drop-leader 1")),
    "compare": ("Compare laws x discretisations x tick lengths on one scenario: a chattering table (TV/s, "
                "high-frequency share, final error) and chattering.png (docs/chattering.md).",
                ("chatterfree compare paper --dt 0.01,0.05,0.1", "chatterfree compare paper --laws continuous,sign --disc explicit,implicit-network")),
    "bench": ("Measure the Zenoh round-trip floor, the co-simulation's lockstep rate against the number of robots, and "
              "the in-process engines (docs/performance.md).",
              ("chatterfree bench --quick", "chatterfree bench --n 4 --n 16 --repeats 2 --json")),
    "sweep": ("Run a scenario over a grid of dotted scenario keys and link-loss seeds, locally or on Dask: results.csv, "
              "sweep.png (docs/robustness.md).",
              ("chatterfree sweep paper --set law.gamma=0.3,0.5,0.7 --set dt=0.01:0.1:4",
               "chatterfree sweep lossy --set topology.loss.p=0:0.5:6 --seeds 5 --engine vectorized")),
    "serve": ("Serve a scenario to role processes started elsewhere (compose, other hosts) and act as their Zenoh router "
              "(docs/deployment.md).",
              ("chatterfree serve paper --run demo --listen tcp/0.0.0.0:7447 --insecure",)),
    "compose": ("Write a compose file that runs a scenario as one container per process (docs/deployment.md).",
                ("chatterfree compose paper -o compose.yaml --run demo",)),
    "view": ("Show a running swarm live in Rerun and/or Foxglove: a read-only Zenoh client of clock, applied, event "
             "and done that never makes the lockstep wait.",
             ("chatterfree view --run demo --connect tcp/127.0.0.1:7447",
              "chatterfree view --run demo --connect tcp/127.0.0.1:7447 --foxglove 8765 --no-rerun")),
    "ros2": ("Mirror a running swarm on a ROS 2 graph without ROS: /robot{i}/odom, /tf, /clock and /leader/odom with "
             "rmw_zenoh's keys, liveliness tokens and attachments (or zenoh-plugin-ros2dds's keys), so `ros2 topic list`, "
             "`ros2 topic echo` and rviz2 on rmw_zenoh see the run (docs/ros2.md). Read-only: it never makes the lockstep "
             "wait, and publishes nothing that moves a robot unless --publish-cmd-vel.",
             ("chatterfree ros2 --run demo --connect tcp/127.0.0.1:7447",
              "chatterfree ros2 --run demo --connect tcp/127.0.0.1:7447 --domain 3 --namespace 'fleet/r{i}' --distro kilted")),
    "rosbag": ("Write a rosbag2 bag (metadata.yaml and MCAP storage with cdr messages) of a run log: /robot{i}/odom, "
               "/robot{i}/cmd_vel, /tf, /clock and /leader/odom of every tick, for `ros2 bag play`, Foxglove and rosbags.",
               ("chatterfree rosbag runs/paper/run.mcap --out runs/paper/bag",)),
    "world": ("Run the world of a co-simulation on its own: the lockstep tick master that integrates every robot "
              "(`chatterfree run` and `compose` start it for you).",
              ("chatterfree world --run demo --listen tcp/127.0.0.1:7447",)),
    "leader": ("Run the leader process of a co-simulation on its own: it publishes the reference of every tick.",
               ("chatterfree leader --run demo --connect tcp/127.0.0.1:7447",)),
    "follower": ("Run one robot's controller process on its own: eq. (6) (or the scenario's python law) on what reaches "
                 "it over Zenoh.",
                 ("chatterfree follower --run demo --connect tcp/127.0.0.1:7447 --id 3",)),
    "record": ("Run the recorder of a co-simulation on its own: it writes run.mcap and summary.json.",
               ("chatterfree record --run demo --connect tcp/127.0.0.1:7447 --out runs/demo",)),
}


class HelpFormatter(argparse.HelpFormatter):
    """argparse's formatter, but paragraphs whose lines are indented (examples) are kept as written,
    and names with hyphens (paper-limits, --run-id) are never split across lines."""

    def _split_lines(self, text: str, width: int) -> list[str]:
        return textwrap.wrap(" ".join(text.split()), width, break_on_hyphens=False)

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        out = []
        for para in text.split("\n\n"):
            lines = para.splitlines()
            if lines and all(line.startswith("  ") or line.endswith(":") for line in lines):
                out.append("\n".join(indent + line for line in lines))
            else:
                out.append(textwrap.fill(" ".join(para.split()), width, initial_indent=indent, subsequent_indent=indent,
                                         break_on_hyphens=False))
        return "\n\n".join(out)


def builtin_scenarios() -> list[str]:
    """The built-in scenario names, read without importing the scenario loader (numpy)."""
    folder = resources.files("chatterfree.consensus").joinpath("scenarios")
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def describe(sub: Any) -> None:
    """Give every subparser of ``sub`` its description, examples and the built-in scenario names."""
    names = ", ".join(builtin_scenarios())
    for name, parser in sub.choices.items():
        if name not in COMMANDS:
            continue
        text, examples = COMMANDS[name]
        parser.description = text
        parser.epilog = "examples:\n" + "\n".join(f"  {e}" for e in examples)
        parser.formatter_class = HelpFormatter
        for action in parser._actions:
            if action.dest == "scenario" and action.help and "built-in" in action.help:
                action.help = f"{action.help}; built-ins: {names}"
