"""The offline in-context backend (no LLM): a deterministic in-context learner that answers every role.

It reads a request's rendered messages back into a prompt (`parse_messages`) and answers from that alone,
so it can use only what the rendered prompt shows (the examples, the query, the ALFRED object vocabulary)
and the sentence encoder; it has no task-type templates. Every action it proposes is an action of an
in-context example, its objects substituted by grounding:

- With knowledge (the Adapter's prediction in the transcript), an example's task objects map to the query's
  by role: the example's object_target becomes the query's, and so on.
- Without it (the no_adapter ablation), the objects an example's instruction mentions map, in order of
  mention, to those the query's instruction mentions.
- Grounding: phrases of an instruction (1-3 words) go to object types by encoder similarity with the type
  names and with the phrases the examples use for their own arguments ("coffee maker" near an example's
  CoffeeMachine), seen objects preferred.

- The Critic values a rollout as its examples value theirs: how much further along the plan an example's
  critic lists the query got than the example did, added to the example's a/b.
- The relabeling roles align the incomplete rollout with the ground-truth rollout the prompt shows.

So the pool, the hindsight samples and the ablations change its answers the way they would an LLM's. It
answers in the text format an LLM would, one text per request (as a model at temperature 0: all n samples
alike), and every caller parses its replies with the same parsers.
"""

from __future__ import annotations

import re
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from hplan.alfred.pddl import NONE, PddlArgs
from hplan.alfred.rollout import STOP, Subgoal, belief
from hplan.alfred.vocab import MOVABLE_RECEPTACLES, OBJECT_TYPES, PICKUPABLE, RECEPTACLES, TOGGLEABLE, affords
from hplan.errors import UsageError
from hplan.llm.backends import Backend, Completion, Request, UsageTotals
from hplan.llm.cache import ResponseCache
from hplan.planner.prompt import (
    ParseError,
    Prompt,
    PromptFormatError,
    Sample,
    Step,
    critic_plan,
    critic_text,
    parse_messages,
    parse_value,
)
from hplan.retrieval import Encoder, type_phrase, unit_rows

DESCRIPTION = "offline in-context backend (no LLM)"
# Part of the model name its answers are cached under: bump it whenever the learner (or the encoder it
# grounds with) answers differently.
VERSION = 4
MENTION_THRESHOLD = 0.55  # cosine similarity above which a phrase names an object type
SEEN_BONUS = 0.05
_STOP_WORDS = frozenset(
    "a an the this that these those it its them one two both some any of on in into onto to from with and then "
    "up down off out at by for is are be there here over under near next inside top front back left right "
    "put place pick take grab move carry set drop turn switch examine look hold bring get slice cut chill "
    "cool heat warm clean rinse wash go walk open close remove leave make sure cooked chilled cold hot warmed "
    "heated cooled cleaned rinsed washed sliced slices piece pieces half chunk microwaved refrigerated "
    "dirty wet frozen".split()
)
_ROLE_KEYS = ("object_target", "mrecep_target", "parent_target", "toggle_target")
_ROLE_OK = {
    "object_target": PICKUPABLE,
    "mrecep_target": MOVABLE_RECEPTACLES,
    "parent_target": RECEPTACLES,
    "toggle_target": TOGGLEABLE,
}


@dataclass(frozen=True)
class Mention:
    start: int
    end: int
    phrase: str
    type: str
    score: float


class Grounder:
    """Instruction phrases to ALFRED object types through the sentence encoder (embeddings memoised)."""

    def __init__(self, encoder: Encoder, types: Sequence[str] = tuple(sorted(OBJECT_TYPES))):
        self.encoder = encoder
        self.types = list(types)
        self._memo: dict[str, np.ndarray] = {}
        self._mentions: dict[tuple, list[Mention]] = {}
        self._naming: dict[tuple[str, str], tuple[int, str] | None] = {}
        self.type_vectors = self.vectors([type_phrase(t) for t in self.types])

    def prepare(self, texts: Sequence[str]) -> None:
        """Encode the phrases of `texts` in one go (a few large batches, not a small one per request)."""
        self.vectors([p for text in dict.fromkeys(texts) for _, _, p in _ngrams(text)])

    def vectors(self, texts: Sequence[str]) -> np.ndarray:
        missing = [t for t in dict.fromkeys(texts) if t not in self._memo]
        if missing:
            for text, vec in zip(missing, unit_rows(self.encoder.encode(missing)), strict=True):
                self._memo[text] = vec
        return np.stack([self._memo[t] for t in texts]) if texts else np.empty((0, 0))

    def _scores(
        self, text: str, lexicon: Sequence[tuple[str, str]], seen: Sequence[str]
    ) -> tuple[list[tuple[int, int, str]], np.ndarray]:
        """The instruction's phrases and their (phrases, types) scores: similarity with the type names, or
        with the examples' own phrase for a type when higher, plus a bonus for the types seen."""
        grams = _ngrams(text)
        if not grams:
            return grams, np.empty((0, len(self.types)))
        g = self.vectors([p for _, _, p in grams])
        scores = g @ self.type_vectors.T
        index = {t: i for i, t in enumerate(self.types)}
        for (_, t), vec in zip(lexicon, self.vectors([phrase for phrase, _ in lexicon]), strict=True):
            if t in index:
                scores[:, index[t]] = np.maximum(scores[:, index[t]], g @ vec)
        seen_set = set(seen)
        return grams, scores + np.array([SEEN_BONUS if t in seen_set else 0.0 for t in self.types])

    def mentions(
        self, text: str, lexicon: Sequence[tuple[str, str]] = (), seen: Sequence[str] = (), threshold: float = 0.0
    ) -> list[Mention]:
        """Non-overlapping phrases of `text` naming object types, best first, each at least `threshold`
        (memoised: the planner asks about the same instruction at every step)."""
        key = (text, tuple(lexicon), tuple(seen), threshold)
        if key not in self._mentions:
            self._mentions[key] = self._select(text, lexicon, seen, threshold)
        return self._mentions[key]

    def _select(
        self, text: str, lexicon: Sequence[tuple[str, str]], seen: Sequence[str], threshold: float
    ) -> list[Mention]:
        grams, scores = self._scores(text, lexicon, seen)
        best = scores.argmax(axis=1)
        ranked = sorted(
            range(len(grams)),
            key=lambda i: (-round(float(scores[i, best[i]]), 6), grams[i][0] - grams[i][1], grams[i][0]),
        )
        taken: list[Mention] = []
        for i in ranked:
            start, end, phrase = grams[i]
            score = float(scores[i, best[i]])
            if score < threshold:
                break
            if all(end <= m.start or start >= m.end for m in taken):
                taken.append(Mention(start, end, phrase, self.types[best[i]], score))
        return taken

    def best_type(
        self, text: str, allowed: frozenset[str], lexicon: Sequence[tuple[str, str]], seen: Sequence[str]
    ) -> str:
        """The allowed type some phrase of `text` names best (below the mention threshold too)."""
        grams, scores = self._scores(text, lexicon, seen)
        if not grams:
            return NONE
        cols = [i for i, t in enumerate(self.types) if t in allowed]
        return self.types[cols[int(scores[:, cols].max(axis=0).argmax())]]

    def naming_phrase(self, text: str, obj_type: str) -> tuple[int, str] | None:
        """(position, phrase) of the phrase of `text` most like the type's name (memoised: every prompt of
        an episode shows the same examples)."""
        key = (text, obj_type)
        if key not in self._naming:
            self._naming[key] = self._naming_phrase(text, obj_type)
        return self._naming[key]

    def _naming_phrase(self, text: str, obj_type: str) -> tuple[int, str] | None:
        grams = _ngrams(text)
        if not grams:
            return None
        sims = self.vectors([p for _, _, p in grams]) @ self.vectors([type_phrase(obj_type)])[0]
        start, _, phrase = grams[int(sims.argmax())]
        return start, phrase


def _ngrams(text: str, longest: int = 3) -> list[tuple[int, int, str]]:
    words = re.findall(r"[a-z]+", text.lower())
    out = []
    for n in range(1, longest + 1):
        for i in range(len(words) - n + 1):
            span = words[i : i + n]
            if span[0] in _STOP_WORDS or span[-1] in _STOP_WORDS:
                continue
            out.append((i, i + n, " ".join(span)))
    return out


class OfflineBackend(Backend):
    """The learner behind the backend interface: answers a request from its rendered messages alone."""

    label = "offline"
    free = True

    def __init__(self, encoder: Encoder, cache: ResponseCache | None = None, model: str = f"offline-v{VERSION}"):
        self.learner = InContextLearner(encoder)
        self.cache = cache
        self.model = model
        self.totals = UsageTotals()

    @classmethod
    def from_config(cls, llm: Any, cache: ResponseCache | None, encoder: Callable[[], Encoder]) -> OfflineBackend:
        """The backend of conf/llm/offline.yaml; its model name carries the learner's version, so that a new
        learner never replays an old one's cached answers."""
        return cls(encoder(), cache, f"{llm.model}-v{VERSION}")

    @classmethod
    def describe(cls, llm: Any) -> str:
        return DESCRIPTION

    def prepare(self, texts: Sequence[str]) -> None:
        self.learner.prepare(texts)

    async def _answer(self, request: Request) -> Completion:
        try:
            prompt = parse_messages(request.messages)
        except (PromptFormatError, ValueError) as exc:
            raise UsageError(f"the offline backend answers only prompts that hplan renders: {exc}") from None
        self.totals.calls += 1
        # a deterministic model: every sample of one request is the same text
        return Completion([self.learner.answer(prompt)] * request.n, 0, 0, 0.0)


class InContextLearner:
    """Answers a `Prompt` (as `parse_messages` reads it back from the rendering) with one text."""

    def __init__(self, encoder: Encoder):
        self.grounder = Grounder(encoder)
        self._roles = {
            "adapter": lambda p: self.adapt(p).render(),
            "actor": lambda p: "\n".join(f"Act: {g}" for g in self.propose(p)[: p.n]),
            "critic": self._critic,
            "plan": lambda p: "\n".join(f"Act: {g}" for g in self.complete(p)),
            "generator": lambda p: f">{self.imagine(p)}",
            "think": lambda p: f"Think: {self.think(p)}",
            "completion": lambda p: "\n".join(map(str, self.relabeled(p)[2])),
            "critic_relabel": self._critic_relabel,
        }

    def answer(self, prompt: Prompt) -> str:
        return self._roles[prompt.role](prompt)

    def prepare(self, texts: Sequence[str]) -> None:
        """Encode what grounding `texts` needs, phrases and then the instructions with their objects masked,
        in a few large batches."""
        self.grounder.prepare(texts)
        self.grounder.vectors([self._masked(t) for t in dict.fromkeys(texts)])

    def answer_messages(self, messages: Sequence[tuple[str, str]]) -> str:
        """What the backend answers: the rendering read back, then answered."""
        return self.answer(parse_messages(messages))

    # --- the adapter -------------------------------------------------------------------------------

    def _lexicon(self, examples: Sequence[Sample]) -> list[tuple[str, str]]:
        """(phrase, type) pairs: the phrase of each example's instruction that names one of its arguments."""
        out = []
        for ex in examples:
            for key in _ROLE_KEYS if ex.pddl is not None else ():
                value = getattr(ex.pddl, key)
                named = self.grounder.naming_phrase(ex.task, value) if value != NONE else None
                if named is not None:
                    out.append((named[1], value))
        return out

    def _masked(self, text: str) -> str:
        """The instruction with the objects it names replaced by "it": what remains says what to do with
        them (chill, slice, two of them), which is what the task's shape depends on."""
        words = re.findall(r"[a-z]+", text.lower())
        for m in self.grounder.mentions(text, threshold=MENTION_THRESHOLD):
            words[m.start : m.end] = ["it"] + [""] * (m.end - m.start - 1)
        return " ".join(w for w in words if w)

    def _role_order(self, ex: Sample) -> list[str]:
        """The example's argument roles in the order its instruction mentions them."""
        assert ex.pddl is not None
        positions = {}
        for key in _ROLE_KEYS:
            value = getattr(ex.pddl, key)
            if value != NONE:
                named = self.grounder.naming_phrase(ex.task, value)
                positions[key] = named[0] if named else 0
        return sorted(positions, key=lambda k: (positions[k], _ROLE_KEYS.index(k)))

    def adapt(self, prompt: Prompt) -> PddlArgs:
        """The seven arguments for the query: the task's shape (which roles, state, sliced, two) by a vote of
        the examples weighted by similarity, its objects by grounding the instruction in the example's order."""
        examples = [e for e in prompt.examples if e.pddl is not None]
        q = prompt.query
        if not examples:
            return PddlArgs()
        masked = [self._masked(t) for t in [q.task, *(e.task for e in examples)]]
        sims = self.grounder.vectors(masked[:1]) @ self.grounder.vectors(masked[1:]).T
        weights = np.exp((sims[0] - sims[0].max()) / 0.05)
        votes: Counter = Counter()
        for w, e in zip(weights, examples, strict=True):
            votes[_shape(e.pddl)] += float(w)
        shape = max(votes, key=lambda s: (votes[s], -min(i for i, e in enumerate(examples) if _shape(e.pddl) == s)))
        model = next(e for e in examples if _shape(e.pddl) == shape)
        lexicon = self._lexicon(examples)
        mentions = sorted(self.grounder.mentions(q.task, lexicon, q.seen, MENTION_THRESHOLD), key=lambda m: m.start)
        words = re.findall(r"[a-z]+", q.task.lower())
        # a place named after "from" is where the object is, not where it goes: it comes last for every role
        order = sorted(
            range(len(mentions)), key=lambda i: ("from" in words[max(0, mentions[i].start - 3) : mentions[i].start], i)
        )
        roles: dict[str, str] = {}
        used: set[int] = set()
        for key in self._role_order(model):
            pick = next((i for i in order if i not in used and mentions[i].type in _ROLE_OK[key]), None)
            if pick is not None:
                used.add(pick)
                roles[key] = mentions[pick].type
            else:
                roles[key] = self.grounder.best_type(q.task, _ROLE_OK[key], lexicon, q.seen)
        state, sliced, two, _ = shape
        return PddlArgs(
            **{k: roles.get(k, NONE) for k in _ROLE_KEYS}, object_state=state, object_sliced=sliced, two_object=two
        )

    # --- the actor ---------------------------------------------------------------------------------

    def _instruction(self, prompt: Prompt, s: Sample) -> str:
        """What a transcript says the task is: its instruction, and the step-by-step ones where shown."""
        return " ".join([s.task, *s.instructions]) if prompt.instructions else s.task

    def _substitution(self, prompt: Prompt, ex: Sample) -> dict[str, str]:
        """Example object type -> query object type."""
        q = prompt.query
        if prompt.knowledge and ex.pddl is not None and q.pddl is not None:
            pairs = [(getattr(ex.pddl, k), getattr(q.pddl, k)) for k in _ROLE_KEYS]
        else:
            ex_text, q_text = self._instruction(prompt, ex), self._instruction(prompt, q)
            ex_m = sorted(self.grounder.mentions(ex_text, threshold=MENTION_THRESHOLD), key=lambda m: m.start)
            q_m = sorted(
                self.grounder.mentions(q_text, seen=q.seen, threshold=MENTION_THRESHOLD), key=lambda m: m.start
            )
            pairs = list(zip([m.type for m in ex_m], [m.type for m in q_m], strict=False))
        out: dict[str, str] = {}
        for a, b in pairs:
            if a != NONE and b != NONE and a not in out:
                out[a] = b
                out[a + "Sliced"] = b + "Sliced"
        return out

    def _substituted(self, prompt: Prompt, ex: Sample) -> list[Step]:
        """The example's steps with its objects replaced by the query's; a step the new object cannot take
        (opening a sink: the vocabulary's affordances say so) is left out."""
        sub = self._substitution(prompt, ex)
        return [s if g is s.subgoal else Step(g, s.feedback) for s in ex.steps if (g := _mapped(sub, s.subgoal))]

    def propose(self, prompt: Prompt) -> list[Subgoal]:
        """Candidate next sub-goals, best first: for each example, the step after the longest run of it that
        ends the query's history (feedback included); failing that, after its successful steps matched in
        order. Longer matches and nearer examples rank first; a sub-goal that has just failed comes last."""
        history = [(s.subgoal, s.ok) for s in prompt.query.steps]
        scored: dict[Subgoal, tuple[int, int]] = {}
        for rank, ex in enumerate(prompt.examples):
            steps = self._substituted(prompt, ex)
            nxt, match = _next_after(history, [(s.subgoal, s.ok) for s in steps])
            if nxt is not None:
                key = (match, -rank)
                if nxt not in scored or key > scored[nxt]:
                    scored[nxt] = key
        if not scored:
            return [STOP]
        ranked = sorted(scored, key=lambda g: scored[g], reverse=True)
        # the feedback says what just failed: propose something else first (an LLM would)
        failed = {s.subgoal for s in prompt.query.steps[-1:] if not s.ok}
        return [g for g in ranked if g not in failed] + [g for g in ranked if g in failed]

    def imagine(self, prompt: Prompt) -> str:
        """The result the examples show for the proposed sub-goal (substituted): the feedback of its first
        occurrence in the nearest example that has it; "OK" when none does."""
        for ex in prompt.examples:
            for s in self._substituted(prompt, ex):
                if s.subgoal == prompt.query.proposal:
                    return s.feedback
        return "OK"

    def complete(self, prompt: Prompt) -> list[Subgoal]:
        """LLM-Planner's rest of the plan: the example the query's successful steps follow furthest (the
        nearest on ties), from where they stopped, then Stop."""
        done = _achieved(prompt.query.steps)
        best: tuple[int, list[Subgoal]] | None = None
        for ex in prompt.examples:
            plan = _achieved(self._substituted(prompt, ex))
            matched, position = _subsequence(done, plan)
            if best is None or matched > best[0]:
                best = (matched, plan[position:])
        return [*(best[1] if best else []), STOP]

    # --- the critic --------------------------------------------------------------------------------

    def value(self, prompt: Prompt) -> tuple[int, int, list[Subgoal]]:
        """(a, b, the sub-goals the task needs) for the query, learnt from the critic examples: the example
        whose plan the query's successful steps follow furthest (the nearest on ties) says what the task
        needs (the plan its critic lists, else its own successful steps, substituted) and what its own
        rollout is worth (a_e/b_e); the query is worth a_e plus how much further along that plan it got than
        the example's rollout did (a difference, so the examples' values move the answer), within 0..b_e."""
        done = _achieved(prompt.query.steps)
        best: tuple[int, int, int, list[Subgoal]] | None = None
        for ex in prompt.examples:
            try:
                a_e, b_e = parse_value(ex.critic)
            except ParseError:
                continue
            sub = self._substitution(prompt, ex)
            own = _achieved(self._substituted(prompt, ex))
            listed = critic_plan(ex.critic)
            plan = own if listed is None else [g for x in listed if (g := _mapped(sub, x)) is not None]
            m_q, _ = _subsequence(done, plan)
            m_e, _ = _subsequence(own, plan)
            if best is None or m_q > best[0]:
                best = (m_q, min(max(a_e + m_q - m_e, 0), b_e), b_e, plan)
        if best is None:
            return 0, 1, []
        return best[1], best[2], best[3]

    def _critic(self, prompt: Prompt) -> str:
        a, b, plan = self.value(prompt)
        return f"Critic: {critic_text(plan, a, b)}"

    # --- the hindsight roles -----------------------------------------------------------------------

    def relabeled(self, prompt: Prompt) -> tuple[int, list[Subgoal], list[Subgoal]]:
        """(matched, R without Stop, the completion) of a relabeling query: how many of the ground-truth
        rollout's sub-goals the incomplete rollout achieved in order, and the actions that finish it from
        its state: the object R holds at that point taken back from where the rollout left it (opening and
        closing its receptacle), steps already true dropped, then the rest of R and Stop."""
        q = prompt.query
        truth = [g for g in q.truth if g.action != "Stop"]
        matched, position = _subsequence(_achieved(q.steps), truth)
        held, opened = belief((s.subgoal, s.ok) for s in q.steps)
        needed, _ = belief((g, True) for g in truth[:position])
        fix: list[Subgoal] = []
        if needed is not None and held != needed:
            where = next((s.subgoal.target for s in reversed(q.steps) if s.ok and s.subgoal.action == "PutObject"), "")
            closed = Subgoal("OpenObject", where) in [s.subgoal for s in q.steps] and where not in opened
            fix = [Subgoal("PickupObject", needed)]
            if closed:
                fix = [Subgoal("OpenObject", where), *fix, Subgoal("CloseObject", where)]
        rest = truth[position:]
        while rest and (
            (rest[0].action == "PickupObject" and rest[0].target == held and not fix)
            or (rest[0].action == "OpenObject" and rest[0].target in opened)
        ):
            rest = rest[1:]
        return matched, truth, [*fix, *rest, STOP]

    def think(self, prompt: Prompt) -> str:
        matched, truth, completion = self.relabeled(prompt)
        failed = [s for s in prompt.query.steps if not s.ok]
        why = f", '{failed[-1].subgoal}' failed ({failed[-1].feedback})" if failed else ""
        todo = ", ".join(map(str, completion[:-1])) or "nothing but Stop"
        return (
            f"According to the groundtruth rollout, in this incomplete rollout, I achieved {matched} of the "
            f"{len(truth)} subgoals{why}; I need to {todo}."
        )

    def _critic_relabel(self, prompt: Prompt) -> str:
        matched, truth, _ = self.relabeled(prompt)
        return f"Critic: {critic_text(truth, matched, len(truth))}"


def _shape(p: PddlArgs | None) -> tuple[str, bool, bool, tuple[str, ...]]:
    """What a task is, without its objects: state, sliced, two objects, and which roles it uses."""
    assert p is not None
    return (p.object_state, p.object_sliced, p.two_object, tuple(k for k in _ROLE_KEYS if getattr(p, k) != NONE))


def _next_after(history: list[tuple[Subgoal, bool]], steps: list[tuple[Subgoal, bool]]) -> tuple[Subgoal | None, int]:
    """The example step after the longest run of `steps` that ends `history`, with the run's length; if no
    run matches, the step after `history`'s successful sub-goals matched in order (length 0)."""
    # a run ending history[-1] ends where the example has that step (with a step after it)
    ends = [i for i in range(len(steps) - 1) if steps[i] == history[-1]] if history else []
    for k in range(min(len(history), len(steps) - 1), 0, -1):
        for i in ends:
            if i + 1 >= k and steps[i + 1 - k : i + 1] == history[-k:]:
                return steps[i + 1][0], k
    if not history:
        return (steps[0][0], 0) if steps else (None, 0)
    plan = [g for g, ok in steps if ok]
    _, position = _subsequence([g for g, ok in history if ok], plan)
    return (plan[position], 0) if position < len(plan) else (None, 0)


def _subsequence(done: Sequence[Subgoal], plan: Sequence[Subgoal]) -> tuple[int, int]:
    """(how many of `plan` appear in order in `done`, the plan position after the last matched)."""
    position = matched = 0
    for g in done:
        if position < len(plan) and plan[position] == g:
            position += 1
            matched += 1
    return matched, position


def _achieved(steps: Sequence[Step]) -> list[Subgoal]:
    """The sub-goals of a transcript that took effect, Stop left out."""
    return [s.subgoal for s in steps if s.ok and s.subgoal.action != "Stop"]


def _mapped(sub: dict[str, str], g: Subgoal) -> Subgoal | None:
    """`g` (a sub-goal read from a prompt: no instance) with its object substituted, or None when the new
    object cannot take the action."""
    target = sub.get(g.target, g.target)
    if target == g.target:
        return g
    return Subgoal(g.action, target) if affords(g.action, target) else None
