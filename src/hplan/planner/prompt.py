"""Structured prompts for every role of the Hindsight Planner, their rendering to chat messages in the
paper's appendix format, the way back from messages to the structure, and the parsers of the replies.

A component builds a `Prompt` (role, in-context examples, query); a chat model gets `prompt.messages()`:
the role's description from the appendix (`src/hplan/prompts/<role>.txt`, word for word) as the system
message, so that providers' prompt caching applies, then "Here are <K> examples:", the examples and the
query in the appendix's framing. `parse_messages` reads a rendered prompt back into a `Prompt`; the offline
backend answers from that alone, so it can only use what the rendered messages show. Every reply goes
through the parsers here, whoever wrote it.

Where the rendering goes beyond the appendix's text (each a choice the appendix leaves open):
- Actor and Critic examples carry the line "Your knowledge about this task is:" with their own PDDL
  arguments when the query carries it, so that the examples show the format the query uses.
- An Actor asked for n > 1 actions gets one line more before `Act:` (`propose_line`) and answers them in one
  reply, one per line: a model at temperature 0 would give n identical samples.
- The hindsight prompts list the incomplete rollout's actions one per line as the appendix's samples do; an
  action the executor refused is marked `(failed: <why>)`, so the relabeler knows what took effect.
- Without the Adapter (no_adapter) the Critic's closing line names only the actions.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cache, lru_cache
from importlib.resources import files

from hplan.alfred.pddl import PddlArgs
from hplan.alfred.rollout import NIL, Subgoal
from hplan.alfred.vocab import ACTIONS
from hplan.llm.client import ParseError

PLANNER_ROLES = ("adapter", "actor", "critic", "plan", "generator")
HINDSIGHT_ROLES = ("think", "completion", "critic_relabel")
ROLES = PLANNER_ROLES + HINDSIGHT_ROLES
CUE = {
    "adapter": "Predict:",
    "actor": "Act:",
    "critic": "Critic:",
    "plan": "Plan:",
    "generator": ">",
    "think": "Think:",
    "completion": "Based on the Think and groundtruth rollout, the new actions append to the incomplete rollout are:",
    "critic_relabel": "Critic:",
}
# the reply's token budget per role (an Actor asked for n actions gets n times its own)
MAX_TOKENS = {
    "adapter": 96,
    "actor": 24,
    "critic": 160,
    "think": 160,
    "completion": 256,
    "critic_relabel": 160,
    "plan": 256,
    "generator": 24,
}
CRITIC_CLOSE = "Based on the **actions** and **Your knowledge about this task** , write a Critic."
CRITIC_CLOSE_NO_KNOWLEDGE = "Based on the **actions** , write a Critic."
RELABEL_CLOSE = "Based on the **ground truth rollout** , write a critic"
_FAILED = re.compile(r"^(.*?) \(failed: (.*)\)$")


@cache
def role_text(role: str) -> str:
    """The role's description (the appendix's `<base_info>`)."""
    return files("hplan").joinpath("prompts", f"{role}.txt").read_text().strip()


def role_of(system: str) -> str | None:
    """The role whose description `system` (a prompt's system message) is; None for another text."""
    return _roles_by_text().get(system)


@cache
def _roles_by_text() -> dict[str, str]:
    return {role_text(r): r for r in ROLES}


@cache
def demos(role: str) -> str:
    """The appendix's two hindsight demonstrations of a relabeling role, word for word."""
    return files("hplan").joinpath("prompts", f"demos_{role}.txt").read_text().strip()


@dataclass(frozen=True)
class Step:
    subgoal: Subgoal
    feedback: str = "OK"  # "OK" or why it failed, as the executor says it

    @property
    def ok(self) -> bool:
        return self.feedback == "OK"


@dataclass(frozen=True)
class Sample:
    """One task transcript: an in-context example or the query of a prompt."""

    task: str
    seen: tuple[str, ...] = ()
    pddl: PddlArgs | None = None  # an adapter example's answer; elsewhere the knowledge about the task
    steps: tuple[Step, ...] = ()  # executed sub-goals with feedback (a relabeling query: the incomplete rollout)
    state: str = ""  # "history information": what is held, which receptacles are open
    critic: str = ""  # a critic example's text, ending "the value is a/b=v"
    instructions: tuple[str, ...] = ()  # the annotation's step-by-step instructions (LLM-Planner "low inst.")
    truth: tuple[Subgoal, ...] = ()  # a relabeling query's ground-truth rollout R
    think: str = ""  # a completion query's reflection
    proposal: Subgoal | None = None  # a generator query's sub-goal whose result to predict


@dataclass(frozen=True)
class Prompt:
    role: str
    examples: tuple[Sample, ...]
    query: Sample
    knowledge: bool = True  # whether transcripts carry "Your knowledge about this task is" (no_adapter: off)
    instructions: bool = False  # whether they carry the step-by-step instructions (LLM-Planner "low inst.")
    n: int = 1  # how many distinct actions an Actor is asked for

    @property
    def max_tokens(self) -> int:
        return MAX_TOKENS[self.role] * self.n

    def messages(self) -> tuple[tuple[str, str], ...]:
        """(role, content) chat messages: the static role text first, then examples and the query."""
        if self.role in HINDSIGHT_ROLES:
            shots, count = [demos(self.role)], 2
        else:
            shots, count = [render_example(self, e) for e in self.examples], len(self.examples)
        user = "\n\n".join([f"Here are {count} examples:", *shots, render_query(self)])
        return (("system", role_text(self.role)), ("user", user))


def propose_line(n: int) -> str:
    """What an Actor asked for n > 1 actions is told (it answers them in one reply)."""
    return f"Propose {n} different actions for this step, best first, one per line."


def _objects(seen: Sequence[str]) -> str:
    return f"The objects you have seen are: {', '.join(seen) if seen else 'none'}"


def one_line(text: str) -> str:
    """Text as one line (annotations hold stray newlines and spaces): every rendered field is one line."""
    return " ".join(text.split())


def _transcript(prompt: Prompt, s: Sample, first: str) -> list[str]:
    lines = [f"{first} {one_line(s.task)}"]
    if prompt.instructions and s.instructions:
        lines.append(f"Step-by-step instructions: {one_line(' '.join(s.instructions))}")
    if prompt.knowledge and s.pddl is not None and prompt.role != "adapter":
        lines.append(f"Your knowledge about this task is: {s.pddl.knowledge()}")
    lines.append(_objects(s.seen))
    return lines


def _history(steps: Sequence[Step]) -> list[str]:
    return [line for st in steps for line in (f"Act: {st.subgoal}", f">{st.feedback}")]


def rollout_lines(steps: Sequence[Step]) -> list[str]:
    """An incomplete rollout as the hindsight prompts list it: one action a line, a refused one marked."""
    return [str(st.subgoal) if st.ok else f"{st.subgoal} (failed: {st.feedback})" for st in steps]


def render_example(prompt: Prompt, s: Sample) -> str:
    lines = _transcript(prompt, s, "Task:")
    if prompt.role == "adapter":
        lines += ["Predict:", (s.pddl or PddlArgs()).render()]
    elif prompt.role == "plan":
        lines += ["Plan:", *(f"Act: {st.subgoal}" for st in s.steps)]
    else:
        lines += _history(s.steps)
        if prompt.role == "critic":
            lines.append(f"Critic: {s.critic}")
    return "\n".join(lines)


def render_query(prompt: Prompt) -> str:
    q = prompt.query
    role = prompt.role
    if role in ("think", "completion"):
        lines = [f"Task: {one_line(q.task)}", "Ground truth rollout:", *map(str, q.truth), "The incomplete rollout:"]
        lines += rollout_lines(q.steps)
        if role == "completion":
            lines.append(f"Think: {q.think}")
    elif role == "critic_relabel":
        lines = [f"Your task is: {one_line(q.task)}", "The rollout by agent is:", *rollout_lines(q.steps)]
        lines += ["The **ground truth rollout** is:", *map(str, q.truth), RELABEL_CLOSE]
    else:
        lines = _transcript(prompt, q, "Your task is:")
        if role == "actor":
            lines.append(f"Your knowledge about the current state is: {q.state}")
        if role != "adapter":
            lines += _history(q.steps)
        if role == "critic":
            lines.append(CRITIC_CLOSE if prompt.knowledge else CRITIC_CLOSE_NO_KNOWLEDGE)
        if role == "generator" and q.proposal is not None:
            lines.append(f"Act: {q.proposal}")
        if role == "actor" and prompt.n > 1:
            lines.append(propose_line(prompt.n))
    lines.append(CUE[role])
    return "\n".join(lines)


# --- back from messages ------------------------------------------------------------------------------


class PromptFormatError(ValueError):
    """Messages that no rendering of this module made."""


def parse_messages(messages: Sequence[tuple[str, str]]) -> Prompt:
    """The `Prompt` a rendering came from, as far as the rendering shows it."""
    role = role_of(messages[0][1]) if len(messages) == 2 else None
    if role is None:
        raise PromptFormatError("not a prompt rendered by hplan (unknown system text)")
    body = messages[1][1]
    if role in HINDSIGHT_ROLES:
        head = f"Here are 2 examples:\n\n{demos(role)}\n\n"
        if not body.startswith(head):
            raise PromptFormatError(f"a {role} prompt without the appendix's demonstrations")
        return Prompt(role, (), _relabel_query(role, body[len(head) :].splitlines()))
    blocks = _blocks(body.splitlines()[1:])
    if not blocks or not blocks[-1][0].startswith("Your task is:"):
        raise PromptFormatError(f"a {role} prompt without its query")
    if blocks[-1][-1] != CUE[role]:
        raise PromptFormatError(f"a {role} prompt that does not end with {CUE[role]!r}")
    examples = tuple(_example(role, tuple(b)) for b in blocks[:-1])
    query_lines = blocks[-1][:-1]
    n = 1
    if role == "actor" and query_lines and (m := re.fullmatch(r"Propose (\d+) different .*", query_lines[-1])):
        n = int(m.group(1))
        query_lines = query_lines[:-1]
    query = _sample(role, query_lines)
    return Prompt(
        role,
        examples,
        query,
        knowledge="Your knowledge about this task is:" in body or CRITIC_CLOSE in body,
        instructions="Step-by-step instructions:" in body,
        n=n,
    )


def _blocks(lines: list[str]) -> list[list[str]]:
    """The lines of each transcript: each starts at a `Task:` or `Your task is:` line."""
    out: list[list[str]] = []
    for line in lines:
        if line.startswith(("Task: ", "Your task is: ")):
            out.append([])
        if out and line:
            out[-1].append(line)
    return out


def _after(line: str, prefix: str) -> str | None:
    return line[len(prefix) :] if line.startswith(prefix) else None


@lru_cache(maxsize=4096)
def _example(role: str, lines: tuple[str, ...]) -> Sample:
    """An example's transcript back into a `Sample`, memoised: a run's prompts show the same few examples
    again and again."""
    return _sample(role, list(lines))


def _sample(role: str, lines: list[str]) -> Sample:
    """One transcript of a planner role back into a `Sample`."""
    fields: dict = {"task": lines[0].partition(": ")[2]}
    steps: list[list] = []  # [sub-goal, feedback]
    predict: list[str] | None = None
    for line in lines[1:]:
        if predict is not None:
            predict.append(line)
        elif (v := _after(line, "Act: ")) is not None:
            steps.append([Subgoal.parse(v), "OK"])
        elif (v := _after(line, ">")) is not None and steps:
            steps[-1][1] = v
        elif (v := _after(line, "Step-by-step instructions: ")) is not None:
            fields["instructions"] = (v,)
        elif (v := _after(line, "Your knowledge about this task is: ")) is not None:
            fields["pddl"] = PddlArgs.from_knowledge(v)
        elif (v := _after(line, "The objects you have seen are: ")) is not None:
            fields["seen"] = () if v == "none" else tuple(v.split(", "))
        elif (v := _after(line, "Your knowledge about the current state is: ")) is not None:
            fields["state"] = v
        elif (v := _after(line, "Critic: ")) is not None:
            fields["critic"] = v
        elif line == "Predict:":
            predict = []
    if predict is not None:
        fields["pddl"] = PddlArgs.parse("\n".join(predict))
    parsed = [Step(g, feedback) for g, feedback in steps]
    if role == "generator" and parsed and lines[-1].startswith("Act: "):
        return Sample(**fields, steps=tuple(parsed[:-1]), proposal=parsed[-1].subgoal)
    return Sample(**fields, steps=tuple(parsed))


def _relabel_query(role: str, lines: list[str]) -> Sample:
    """A hindsight prompt's query: the renamed task, R, the incomplete rollout and (completion) the Think."""
    task = lines[0].partition(": ")[2]
    sections: dict[str, list[str]] = {}
    current = ""
    think = ""
    for line in lines[1:]:
        if line in ("Ground truth rollout:", "The **ground truth rollout** is:"):
            current = "truth"
        elif line in ("The incomplete rollout:", "The rollout by agent is:"):
            current = "attempt"
        elif (v := _after(line, "Think: ")) is not None:
            think, current = v, ""
        elif line in (CUE[role], RELABEL_CLOSE):
            current = ""
        elif current:
            sections.setdefault(current, []).append(line)
    steps = []
    for line in sections.get("attempt", []):
        m = _FAILED.match(line)
        steps.append(Step(Subgoal.parse(m.group(1)), m.group(2)) if m else Step(Subgoal.parse(line)))
    truth = tuple(Subgoal.parse(x) for x in sections.get("truth", []))
    return Sample(task, steps=tuple(steps), truth=truth, think=think)


# --- parsers of the replies ------------------------------------------------------------------------


_ACT = re.compile(r"(?:Act:\s*)?([A-Za-z]+)\s*:\s*([A-Za-z]+)")
# an action of up to two words and an object of up to three: "Pick up : Apple", "Put : dining table"
_BARE_ACT = re.compile(
    r"\s*(?:Act:\s*)?([A-Z][A-Za-z]*(?: [A-Za-z]+)?)\s*(?::\s*([A-Za-z]+(?: [A-Za-z]+){0,2}))?\s*\.?\s*"
)
_VALUE = re.compile(r"value is\s*(\d+)\s*/\s*(\d+)")
_CRITIC_PLAN = re.compile(r"the following things in order: (.*?)\. There are \d+ subgoals")


def parse_action(text: str) -> Subgoal:
    """The first action of a reply: `Act: <Action> : <Object>` with a known action, or a line that is only
    `<Word> : <Word>` (an action name the legal-space mapper maps); the `Act:` may be left out."""
    actions = parse_actions(text, stop_at_stop=False)
    return actions[0]


def parse_actions(text: str, stop_at_stop: bool = True) -> list[Subgoal]:
    """Every action line of a reply in order (a completion's: up to and including Stop)."""
    out: list[Subgoal] = []
    for line in text.strip().splitlines():
        g = _line_action(line)
        if g is None:
            continue
        out.append(g)
        if stop_at_stop and g.action == "Stop":
            break
    if not out:
        raise ParseError(f"no '<Action> : <Object>' line in {text[:120]!r}")
    return out


def _line_action(line: str) -> Subgoal | None:
    """A known action anywhere in the line; else a line that is only `<Action words> : <object words>`."""
    m = _ACT.search(line)
    if m and m.group(1) in ACTIONS:
        return Subgoal(m.group(1), NIL if m.group(1) == "Stop" else m.group(2))
    m = _BARE_ACT.fullmatch(line)
    if m and (m.group(2) or m.group(1) == "Stop"):
        return Subgoal(m.group(1), NIL if m.group(1) == "Stop" else m.group(2))
    return None


def parse_pddl(text: str) -> PddlArgs:
    try:
        return PddlArgs.parse(text)
    except ValueError as exc:
        raise ParseError(str(exc)) from None


def parse_value(text: str) -> tuple[int, int]:
    """The a/b of `... the value is a/b=v`; b > 0 and 0 <= a <= b."""
    m = _VALUE.search(text)
    if not m or int(m.group(2)) == 0 or int(m.group(1)) > int(m.group(2)):
        raise ParseError(f"no 'the value is a/b' with 0 <= a <= b, b > 0, in {text[:120]!r}")
    return int(m.group(1)), int(m.group(2))


def parse_feedback(text: str) -> str:
    """A generator's predicted result: "OK" or the reason it would fail."""
    body = text.strip().lstrip(">").strip()
    if not body:
        raise ParseError("an empty predicted result")
    line = body.splitlines()[0].strip()
    return "OK" if line.rstrip(".").upper() == "OK" else line


def parse_think(text: str) -> str:
    body = text.strip().removeprefix("Think:").strip()
    if not body:
        raise ParseError("an empty reflection")
    return body.splitlines()[0]


def parse_critic(text: str) -> str:
    """A critic's text (its value must parse), kept whole for critic examples."""
    parse_value(text)
    return " ".join(text.strip().removeprefix("Critic:").split())


def critic_text(plan: Sequence[Subgoal], a: int, b: int) -> str:
    """A critic in the appendix's form, listing the sub-goals the task needs, worth a/b: what a critic
    example says when hplan writes it (ground-truth critic samples, the offline backend)."""
    things = ", ".join(map(str, plan)) or "Stop : NIL"
    return (
        f"In this task, I need to do the following things in order: {things}. There are {len(plan)} subgoals "
        f"in all, I achieved {a} of them, the value is {a}/{max(b, 1)}={a / max(b, 1):.2f}"
    )


def critic_plan(text: str) -> list[Subgoal] | None:
    """The sub-goals a critic in `critic_text`'s form lists, or None for a critic in other words."""
    m = _CRITIC_PLAN.search(text)
    if not m:
        return None
    out = [_line_action(part) for part in m.group(1).split(", ")]
    return None if any(g is None for g in out) else [g for g in out if g is not None and g.action != "Stop"]
