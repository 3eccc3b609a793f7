"""summary.json's rig_health counts the faults of every session of a run (issue 45, item 10): the
backend's own counts start again at each connect, so a resumed run's earlier faults and give-ups
come from its faults.csv."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

from training.run.summary import fault_log_counts, rig_health

HEADER = "time_utc,monotonic_s,servo_id,kind,action,attempt,outcome,detail\n"
FIRST_SESSION = [  # a fault recovered, then one the backend gave up on: the session ended there
    "t,1.0,3,overload,detected,0,fault,overload", "t,1.2,3,overload,reboot,1,ack,", "t,1.5,3,overload,recovered,1,ok,",
    "t,2.0,,packets,episode-summary,1,ok,", "t,3.0,5,silent,detected,0,fault,no answer",
    "t,3.1,5,silent,detected,1,no answer to ping,", "t,4.0,,backend,given-up,3,failed,step kept failing",
]
SECOND_SESSION = [  # resumed: an operator was asked and answered, one episode faulted
    "t,0.5,7,overload,detected,0,fault,overload", "t,0.6,7,overload,manual,manual,asking,check servo 7",
    "t,9.0,7,overload,operator,manual,retry", "t,9.5,7,overload,recovered,manual,ok,",
    "t,10.0,,packets,episode-summary,1,faulted,",
]


def test_the_whole_runs_faults_are_counted_across_its_sessions(tmp_path: Path) -> None:
    path = tmp_path / "faults.csv"
    path.write_text(HEADER + "\n".join(FIRST_SESSION + SECOND_SESSION) + "\n")
    counts = fault_log_counts(path)
    assert counts == {"faults": 3, "recoveries": 2, "given_up": 1, "operator_answers": 1, "operator_waits": 1,
                      "episodes_logged": 2, "episodes_faulted": 1}
    # beside this session's own counts (here a stand-in backend that saw only the second session)
    backend = SimpleNamespace(health=lambda: {"faults": 1, "recoveries": 1})
    health = rig_health(SimpleNamespace(backend=backend), path)
    assert health["faults"] == 1 and health["whole_run"]["faults"] == 3 and health["whole_run"]["given_up"] == 1
    # in sim there is no faults.csv and nothing is added
    assert rig_health(SimpleNamespace(), tmp_path / "none.csv") == {}
