#!/usr/bin/env python3
"""A robot-side client of `arpc serve`, in the standard library alone.

`ArpcPolicy` starts `arpc serve CHECKPOINT` (or connects to one started with
`--listen HOST:PORT`), reads its hello line and turns each call into one
request line and its answer:

    with ArpcPolicy("runs/demo/train/checkpoint.safetensors") as policy:
        print(policy.hello["fields"])          # what a request holds
        answer = policy.decide({"state": [...], "action": [...]}, seed=3)
        robot.run(answer["execute"])           # the executed positions, in order
        # an operator's safety box for this one decision
        policy.decide(fields, greedy=True, limits={"action": [100, 400]})
        # how likely the policy finds a proposed chunk (gate it before running)
        policy.score(fields, answer["tokens"])["log_p"]

An answer the server refuses raises `ArpcError` with its message; the server
goes on. Over TCP the server answers one client at a time, and a client that
connects takes over: the one it replaced gets `ArpcError` at its next call
(connect again to be served again). Run this file to try a checkpoint (`--check` runs the calls above
and checks what they answer; the tests run it so).
"""

import argparse
import json
import socket
import subprocess
import sys


class ArpcError(RuntimeError):
    """A request the server refused: the message names the problem."""


class ArpcPolicy:
    """One `arpc serve` conversation: `decide`, `score`, `close`."""

    def __init__(self, checkpoint=None, *, address=None, arpc="arpc", args=()):
        self._proc = None
        self._sock = None
        if address is not None:
            host, port = address.rsplit(":", 1)
            self._sock = socket.create_connection((host, int(port)))
            self._r = self._sock.makefile("r", encoding="utf-8")
            self._w = self._sock.makefile("w", encoding="utf-8")
        else:
            if checkpoint is None:
                raise ValueError("give a checkpoint to serve, or the address of a server")
            self._proc = subprocess.Popen(
                [arpc, "serve", checkpoint, *args],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                text=True,
                bufsize=1,
            )
            self._r, self._w = self._proc.stdout, self._proc.stdin
        line = self._r.readline()
        if not line:
            code = self._proc.wait(timeout=30) if self._proc is not None else None
            self._proc = None
            raise ArpcError(f"the server ended before its hello line (exit status {code})")
        self.hello = json.loads(line)
        self._id = 0

    def _ask(self, request):
        self._id += 1
        request = {"id": self._id, **request}
        try:
            self._w.write(json.dumps(request) + "\n")
            self._w.flush()
            line = self._r.readline()
        except OSError as e:
            line, why = "", f" ({e})"
        else:
            why = ""
        if not line:
            if self._sock is not None:
                raise ArpcError(
                    "the server closed the connection: it ended, or another client connected "
                    f"and took over{why}"
                )
            raise ArpcError("the server ended")
        answer = json.loads(line)
        if "error" in answer:
            raise ArpcError(answer["error"])
        return answer

    def decide(self, fields, *, seed=None, greedy=False, given=None, best_of=None, limits=None):
        """The policy's decision after `fields` (each field's latest steps,
        the current one last): `execute`, `tokens`, `seed`, `ms`."""
        request = {"fields": fields}
        if greedy:
            request["greedy"] = True
        if seed is not None:
            request["seed"] = seed
        if given:
            request["given"] = given
        if best_of is not None:
            request["best_of"] = best_of
        if limits:
            request["limits"] = limits
        return self._ask(request)

    def score(self, fields, tokens, *, limits=None):
        """`+log p` of every generated value in `tokens` (as `decide`'s
        `tokens` holds them) after `fields`: `log_p` (None when a value lies
        outside its limits), per position under `tokens`."""
        request = {"fields": fields, "score": tokens}
        if limits:
            request["limits"] = limits
        return self._ask(request)

    def close(self):
        if self._proc is not None:
            self._proc.stdin.close()
            self._proc.wait(timeout=30)
            self._proc = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _values(answer, token):
    return [x for value in answer["tokens"].get(token, []) for x in value]


def check(policy, fields):
    """The calls of the module's example, and what they must answer."""
    a = policy.decide(fields, seed=3)
    b = policy.decide(fields, seed=3)
    assert (a["execute"], a["tokens"]) == (b["execute"], b["tokens"]), "one seed, one decision"
    assert a["execute"], "nothing to execute"
    bounded = [n for n, f in policy.hello["fields"].items() if "limits" in f]
    for name in bounded:
        lo, hi = policy.hello["fields"][name]["limits"][0]
        mid, quarter = (lo + hi) / 2, (hi - lo) / 4
        box = [mid - quarter, mid + quarter]
        g = policy.decide(fields, greedy=True, limits={name: box})
        tokens = [t for t, e in policy.hello["tokens"].items() if e.get("bounded")]
        for t in tokens:
            for x in _values(g, t):
                assert box[0] - 1e-3 <= x <= box[1] + 1e-3, f"{t} {x} outside {box}"
    s = policy.score(fields, a["tokens"])
    assert s["log_p"] is not None, s
    try:
        policy.decide(fields, seed=1, limits={"no_such_field": [0, 1]})
    except ArpcError as e:
        assert "no field `no_such_field`" in str(e), e
    else:
        raise AssertionError("an unknown field was not refused")
    return a, s, len(bounded)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoint", nargs="?", help="a checkpoint to serve")
    ap.add_argument("--address", help="HOST:PORT of a running `arpc serve --listen`")
    ap.add_argument("--arpc", default="arpc", help="the arpc binary (default: arpc on PATH)")
    ap.add_argument(
        "--step",
        help='one step of every field the policy reads, as JSON ({"state": [..], ...}), '
        "repeated for the steps it reads (default: zeros)",
    )
    ap.add_argument("--check", action="store_true", help="check the answers, print ok")
    args = ap.parse_args(argv)
    try:
        return _run(args)
    except (ArpcError, OSError) as e:
        print(f"serve_client: {e}", file=sys.stderr)
        return 1


def _run(args):
    with ArpcPolicy(args.checkpoint, address=args.address, arpc=args.arpc) as policy:
        hello = policy.hello
        step = json.loads(args.step) if args.step else {}
        fields = {}
        for name, f in hello["fields"].items():
            n = 1
            for d in f["shape"]:
                n *= d
            fields[name] = [step.get(name, [0.0] * n)] * f["steps"]
        if args.check:
            a, s, narrowed = check(policy, fields)
            if args.address is not None:
                # a client that connects takes over: this one is refused next
                with ArpcPolicy(address=args.address) as other:
                    assert other.decide(fields, greedy=True)["execute"]
                    try:
                        policy.decide(fields, greedy=True)
                    except ArpcError as e:
                        assert "took over" in str(e), e
                    else:
                        raise AssertionError("the client taken over from was answered")
            print(
                f"ok: `{hello['spec']}` executes {len(a['execute'])} values, log p "
                f"{s['log_p']:.2f}, {narrowed} field(s) narrowed"
            )
        else:
            a = policy.decide(fields, greedy=True)
            print(f"`{hello['spec']}` (hash {hello['spec_hash']}) answered in {a['ms']} ms:")
            print(json.dumps(a["tokens"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
