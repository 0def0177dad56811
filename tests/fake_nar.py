"""A small stand-in for ONA's `NAR shell`, speaking the same protocol, for tests without ONA.
(`FAKE_NAR_MODE`: see below.)

Config lines (`*...`) are taken silently; a Narsese line is echoed as `Input: ...`; a goal
`good! :|:` makes it execute an operation: one it has seen rewarded in the current state
(`good. :|:` right after), otherwise a babbled one, alternating; an integer line N ends the
batch with `done with N additional inference steps.`. `*crash` exits mid-protocol.
"""

import os
import sys

# FAKE_NAR_MODE=feedback-ops: goals execute nothing; every feedback line executes ^left, as ONA
# may while it takes in feedback.
FEEDBACK_OPS = os.environ.get("FAKE_NAR_MODE") == "feedback-ops"

ops = {}
names = {}
state = None
last = None
babble = 0
for raw in sys.stdin:
    line = raw.strip()
    if line.startswith("*setopname"):
        _, k, name = line.split()
        names[int(k)] = name
    elif line == "*crash":
        sys.exit(3)
    elif line.startswith("*"):
        continue
    elif line.lstrip("-").isdigit():
        print(f"done with {int(line)} additional inference steps.", flush=True)
    else:
        print(f"Input: {line}", flush=True)
        if line.endswith("--> state>. :|:"):
            state = line
        elif FEEDBACK_OPS and line.startswith("good. :|:"):
            print(f"{names[1]} executed with args ", flush=True)
        elif FEEDBACK_OPS:
            continue
        elif line == "good! :|:" and names:
            choice = ops.get(state)
            if choice is None:
                babble += 1
                choice = names[1 + babble % len(names)]
            last = (state, choice)
            print(f"{choice} executed with args ", flush=True)
        elif line == "good. :|:" and last:
            ops[last[0]] = last[1]
        elif line == "good. :|: %0%" and last:
            ops.pop(last[0], None)
