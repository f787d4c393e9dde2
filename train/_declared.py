"""The declared ``cfw`` commands: name, module and one-line help of each, read without importing any command module.

``cfw --help`` and ``cfw <group>`` list these rows; ``cfw <group> <cmd>`` imports only that row's module, which
registers the command with :func:`train._command.command` (see there for how to add one). Keep rows grouped.
"""

from __future__ import annotations

__all__ = ["COMMANDS", "GROUPS", "declared"]

GROUPS: dict[str, str] = {
    "safety": "voxel swept-volume collision detection (safety_gpu)",
    "knife": "plastering-knife simulator, dataset and estimator (knife_net)",
    "tune": "batch impedance tuning over many worlds",
    "train": "training entry points (policies, estimators)",
    "control": "compliance control, stability analysis, servo models (controllers)",
    "plaster": "the closed plastering inclination loop",
    "bench": "side-by-side performance runs",
    "reproduce": "reproduce the thesis' tables and figures",
    "pbd": "programming by demonstration: pen calibration, workspace sketching, localization",
    "sweep": "hyperparameter sweeps over whole commands (Ray Tune + Optuna; the [scale] extra)",
}

# name: (module under train/, one-line help); `cfw reproduce NAME` rows come from train.experiments (declared()).
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("_cmd_demo", "load the KR10, batched FK/Jacobian on the device, rerun recording"),
    "info": ("_cmd_info", "versions, devices found, Warp kernel cache"),
    "bench envs": ("_cmd_bench", "env-steps/s: batched analytic and MuJoCo Warp envs vs a Python loop and MuJoCo C"),
    "control stability": ("_cmd_control", "3-mass contact model: root loci, K_f,max per case, step responses"),
    "control servo": (
        "_cmd_control_drill",
        "Table 6.2: joint identification, PD design, drill-tip deviation (Fig 6.11)",
    ),
    "control dmp": ("_cmd_control_drill", "drilling DMP (Eq 4.21-4.23) on a peck-drilling demonstration"),
    "knife make-dataset": (
        "_cmd_knife_data",
        "simulated RGB-D knife dataset of a stream profile (target, family, OOD families)",
    ),
    "knife pretrain": ("_cmd_knife", "train every layer on a broad synthetic source set"),
    "knife train": (
        "_cmd_knife",
        "train the estimator: --stream (the one-command recipe on device-rendered frames), or on a dataset",
    ),
    "knife eval": (
        "_cmd_knife_eval",
        "MAE/p95/R² of a checkpoint on a split and per OOD family, predicted-vs-true PNGs, predictions.csv",
    ),
    "knife bench": (
        "_cmd_knife_eval",
        "estimator latency/throughput (CPU batch 1, CUDA graph, batched) and simulator images/s",
    ),
    "plaster run": (
        "_cmd_plaster",
        "the inclination loop on a stepped surface per mode (cnn, oracle, truth, open loop), Fig 6.19/6.20 PNGs",
    ),
    "plaster identify": ("_cmd_plaster", "fit G(s) = K / (a2 s^2 + a1 s + 1) to the inner inclination loop (Eq 6.18)"),
    "plaster design": ("_cmd_plaster", "PI gains for the identified inner loop, the estimate's latency included"),
    "plaster bench": ("_cmd_plaster", "simulated world-seconds per second (oracle / cnn, batch sizes)"),
    "pbd calibrate-pen": ("_cmd_pbd", "virtual-pen calibration: pivot, orientation, line pen (Tables 4.2-4.5)"),
    "pbd box": ("_cmd_pbd", "obstacle box from 3 (+1) marked points (Eq 4.10-4.15) into a scene JSON + MoveIt export"),
    "pbd localize": ("_cmd_pbd", "localize known objects (KR10 base, a mould) from pen-scribble clouds (§4.2.3.3)"),
    "reproduce list": ("_cmd_reproduce", "the registered thesis experiments (name, thesis reference, title)"),
    "reproduce all": (
        "_cmd_reproduce",
        "run every registered experiment; writes report.md (ours vs the thesis, verdicts)",
    ),
    "safety reproduce": (
        "_cmd_safety",
        "thesis Table 5.2, one configuration (S_d, voxels, sensors, timing noise); cfw reproduce table5.2 runs all",
    ),
    "safety scenarios": (
        "_cmd_safety",
        "seeded scenario study: tool / elbow / forearm / walking person, speeds 1-3x, ramps",
    ),
    "safety bench": (
        "_cmd_safety",
        "safety-cycle latency: depth on CPU, 2 depth images on GPU (CUDA graph), 1M points",
    ),
    "safety calibrate-sensor": (
        "_cmd_sensor",
        "sensor extrinsics T_S,k from the robot's cloud at q0 (§5.1.1, Table 5.1)",
    ),
    "sweep run": (
        "_cmd_sweep",
        "Ray Tune + Optuna over a command's --set overrides, repeated over seeds; results table, best config",
    ),
    "train ppo": (
        "_cmd_train",
        "SB3 PPO variable-impedance policy on the batched env; --evaluate vs tuned fixed parameters",
    ),
    "train adapt": (
        "_cmd_train_adapt",
        "changing-material task: SB3 PPO/SAC vs a return-optimized fixed set and the oracle gain schedule, seeds",
    ),
    "tune impedance": (
        "_cmd_tune",
        "grid search + CEM over impedance parameters in thousands of batched worlds; stability map",
    ),
}


def declared() -> dict[str, tuple[str, str]]:
    """Every command, ``name -> (module, help)``: :data:`COMMANDS` plus ``reproduce NAME`` per declared experiment."""
    from .experiments import EXPERIMENTS  # declarations only: no experiment module is imported

    table = dict(COMMANDS)
    for e in EXPERIMENTS.values():
        table[f"reproduce {e.name}"] = ("_cmd_reproduce", f"{e.thesis}: {e.title}")
    return table
