"""gym-pusht behind a line protocol, for `arpc eval --env gym-pusht`.

arpc runs this with `python3 -c`, so the policy (Rust) steps gym-pusht
itself (Python) and the two simulators can be compared on one checkpoint.
Requests (one JSON object a line on stdin):
  {"reset": SEED}             -> {"obs": [5 floats]}
  {"step": [x, y]}            -> {"obs": [...], "reward": r, "coverage": c, "success": bool}
Floats are sent as IEEE-754 bit patterns (u64) so nothing is lost in transit.
"""

import json
import os
import struct
import sys

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")


def bits(x):
    return struct.unpack("<Q", struct.pack("<d", float(x)))[0]


def unbits(u):
    return struct.unpack("<d", struct.pack("<Q", int(u)))[0]


def main():
    try:
        import gymnasium as gym
        import gym_pusht  # noqa: F401
        import numpy as np
    except ImportError as e:
        print(json.dumps({"error": f"cannot import gym-pusht ({e}); install it with `pip install gym-pusht==0.1.8`"}), flush=True)
        return
    env = gym.make("gym_pusht/PushT-v0", obs_type="state", max_episode_steps=10**9)
    print(json.dumps({"ready": True}), flush=True)
    for line in sys.stdin:
        req = json.loads(line)
        if "reset" in req:
            obs, _ = env.reset(seed=int(req["reset"]))
            out = {"obs": [bits(v) for v in obs]}
        elif "step" in req:
            a = np.array([unbits(v) for v in req["step"]], dtype=np.float64)
            obs, reward, terminated, _, info = env.step(a)
            out = {
                "obs": [bits(v) for v in obs],
                "reward": bits(reward),
                "coverage": bits(info["coverage"]),
                "success": bool(terminated),
            }
        else:
            out = {"error": f"unknown request {line.strip()}"}
        print(json.dumps(out), flush=True)


if __name__ == "__main__":
    main()
