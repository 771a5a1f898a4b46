"""Replays action sequences through gym-pusht 0.1.8 and prints every state.

Read by sim/tests/conformance.rs. Input (stdin, JSON): a list of episodes,
each {"seed": int} or {"state": [5 floats]}, with "actions": [[x, y], ...].
Output (stdout, JSON): per episode, the start and per-step records with
floats as their IEEE-754 bit patterns (u64), so the comparison is bit-exact.
With "render": true the 96x96 observation images come back too (flat lists).
"""

import json
import os
import struct
import sys

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
import gymnasium as gym  # noqa: E402
import gym_pusht  # noqa: E402,F401
import numpy as np  # noqa: E402


def bits(x):
    return struct.unpack("<Q", struct.pack("<d", float(x)))[0]


def record(env, coverage):
    u = env.unwrapped
    return {
        "agent": [bits(u.agent.position.x), bits(u.agent.position.y)],
        "agent_vel": [bits(u.agent.velocity.x), bits(u.agent.velocity.y)],
        "block": [bits(u.block.position.x), bits(u.block.position.y)],
        "angle": bits(u.block.angle),
        "coverage": bits(coverage),
        "keypoints": [bits(v) for v in u.get_keypoints(u._block_shapes).flatten()],
    }


def main():
    request = json.load(sys.stdin)
    out = []
    for ep in request["episodes"]:
        render = ep.get("render", False)
        env = gym.make("gym_pusht/PushT-v0", obs_type="pixels_agent_pos" if render else "state")
        if "seed" in ep:
            obs, info = env.reset(seed=ep["seed"])
        else:
            obs, info = env.reset(options={"reset_to_state": ep["state"]})
        u = env.unwrapped
        start = record(env, u._get_coverage())
        if render:
            start["pixels"] = obs["pixels"].flatten().tolist()
        steps = []
        for a in ep["actions"]:
            obs, reward, terminated, truncated, info = env.step(np.array(a, dtype=np.float64))
            r = record(env, info["coverage"])
            r["reward"] = bits(reward)
            r["terminated"] = bool(terminated)
            r["truncated"] = bool(truncated)
            if render:
                r["pixels"] = obs["pixels"].flatten().tolist()
            elif not isinstance(obs, dict):
                r["obs"] = [bits(v) for v in obs]
            steps.append(r)
        out.append({"start": start, "steps": steps})
        env.close()
    json.dump(out, sys.stdout)


if __name__ == "__main__":
    main()
