"""Key expressions of DESIGN.md's key table, built in one place.

Every service builds its keys from a :class:`Keys` for its namespace; no
service writes a key as a string literal. Other packages add roles and rows to the table through
entry-point group ``apprentice.keys`` (:class:`KeyExtension`, at the end; docs/extending.md).

Why one module, over 600 lines: it is one table - the :class:`Keys` builders, the ownership rows of
:data:`KEY_TABLE` that name them, the grants computed from the rows, and the rows other packages
add - and each part is checked against the others (every row's builder exists, every role it
names is known). The ACL generated from the grants is :mod:`protocols.acl`'s.
"""

from __future__ import annotations

import functools
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib.metadata import entry_points

from .errors import UsageError

DEFAULT_NS = "apprentice"
_CHUNK = re.compile(r"^[A-Za-z0-9_\-.]+$")


def check_chunk(value: str, what: str) -> str:
    """A single key chunk: letters, digits, ``_ - .``; no wildcards or slashes."""
    if not value or not _CHUNK.match(value):
        raise ValueError(f"{what} {value!r} is not a valid key chunk (letters, digits, '_', '-', '.')")
    return value


def check_namespace(ns: str) -> str:
    """A namespace is one or more chunks joined by '/'."""
    if not ns:
        raise ValueError("namespace must not be empty")
    for part in ns.split("/"):
        check_chunk(part, "namespace part")
    return ns


@dataclass(frozen=True, slots=True)
class Keys:
    """Key builders under namespace ``ns`` (default ``apprentice``)."""

    ns: str = DEFAULT_NS

    def __post_init__(self) -> None:
        check_namespace(self.ns)

    # ---- everything
    @property
    def all(self) -> str:
        return f"{self.ns}/**"

    # ---- sim_host
    @property
    def clock(self) -> str:
        return f"{self.ns}/sim/clock"

    @property
    def world(self) -> str:
        return f"{self.ns}/sim/world"

    @property
    def events(self) -> str:
        return f"{self.ns}/sim/events"

    @property
    def info(self) -> str:
        """Queryable: static map, grid and robot descriptions (URDF)."""
        return f"{self.ns}/sim/info"

    @property
    def reset(self) -> str:
        """Queryable: reset the world with a seed."""
        return f"{self.ns}/sim/reset"

    @property
    def control(self) -> str:
        """Queryable: start / pause / stop the lockstep clock."""
        return f"{self.ns}/sim/control"

    def sandbox(self, worker: str) -> str:
        """Queryable of one sandbox worker (episodes in PyBullet)."""
        return f"{self.ns}/sim/sandbox/{check_chunk(worker, 'worker')}"

    @property
    def sandbox_all(self) -> str:
        return f"{self.ns}/sim/sandbox/*"

    # ---- robots
    def robot_state(self, name: str) -> str:
        return f"{self.ns}/robots/{check_chunk(name, 'robot')}/state"

    def robot_cmd(self, name: str) -> str:
        return f"{self.ns}/robots/{check_chunk(name, 'robot')}/cmd"

    def robot_skill(self, name: str) -> str:
        return f"{self.ns}/robots/{check_chunk(name, 'robot')}/skill"

    def robot_action(self, name: str) -> str:
        """The MDP action an outside environment commands a robot of role ``agent`` to take
        (services.envs.sim_env)."""
        return f"{self.ns}/robots/{check_chunk(name, 'robot')}/action"

    def robot_decision(self, name: str) -> str:
        """A robot of role ``agent`` waits for its next MDP action, at this state and tick."""
        return f"{self.ns}/robots/{check_chunk(name, 'robot')}/decision"

    @property
    def robot_cmd_all(self) -> str:
        return f"{self.ns}/robots/*/cmd"

    @property
    def robot_state_all(self) -> str:
        return f"{self.ns}/robots/*/state"

    # ---- sensors
    def camera_image(self, camera: str) -> str:
        """A rendered camera's frames with their calibration (sim_host.camera; the observer's ``--source camera``)."""
        return f"{self.ns}/sensors/{check_chunk(camera, 'camera')}/image"

    @property
    def camera_image_all(self) -> str:
        return f"{self.ns}/sensors/*/image"

    # ---- observer
    def mdp_state(self, target: str) -> str:
        return f"{self.ns}/observer/{check_chunk(target, 'target')}/mdp_state"

    @property
    def mdp_state_all(self) -> str:
        return f"{self.ns}/observer/*/mdp_state"

    def trajectory(self, target: str) -> str:
        return f"{self.ns}/observer/{check_chunk(target, 'target')}/trajectory"

    # ---- planner
    @property
    def planner_reward(self) -> str:
        return f"{self.ns}/planner/reward"

    @property
    def planner_counts(self) -> str:
        return f"{self.ns}/planner/counts"

    @property
    def planner_policy(self) -> str:
        return f"{self.ns}/planner/policy"

    def planner_team_policy(self, learner: str) -> str:
        """A team learner's decomposed best response (over its own state and its neighbours')."""
        return f"{self.ns}/planner/policy/{check_chunk(learner, 'robot')}"

    @property
    def planner_request(self) -> str:
        """Queryable: run IRL / sampling / best response on request."""
        return f"{self.ns}/planner/request"

    @property
    def planner_all(self) -> str:
        return f"{self.ns}/planner/**"

    # ---- orchestrator
    @property
    def run_phase(self) -> str:
        return f"{self.ns}/run/phase"

    @property
    def run_result(self) -> str:
        return f"{self.ns}/run/result"

    @property
    def run_all(self) -> str:
        return f"{self.ns}/run/**"

    # ---- liveliness tokens
    def alive_service(self, name: str) -> str:
        """Declared by every service once it is ready (launcher readiness)."""
        return f"{self.ns}/alive/service/{check_chunk(name, 'service')}"

    @property
    def alive_service_all(self) -> str:
        return f"{self.ns}/alive/service/*"

    @property
    def stack_services_all(self) -> str:
        """The readiness tokens of every stack under ``<ns>/stacks/`` (``apprentice run --stacks remote``)."""
        return f"{self.ns}/stacks/*/alive/service/*"

    def alive_controller(self, robot: str) -> str:
        """Declared by a robot controller that takes part in lockstep."""
        return f"{self.ns}/alive/controller/{check_chunk(robot, 'robot')}"

    @property
    def alive_controller_all(self) -> str:
        return f"{self.ns}/alive/controller/*"

    def alive_observer(self, target: str) -> str:
        """Declared by the observer of ``target``, which takes part in lockstep (one mdp_state per tick)."""
        return f"{self.ns}/alive/observer/{check_chunk(target, 'target')}"

    @property
    def alive_observer_all(self) -> str:
        return f"{self.ns}/alive/observer/*"

    @property
    def alive_clock(self) -> str:
        """Declared by sim_host while its clock runs (a controller silent while it is absent is not stalled)."""
        return f"{self.ns}/alive/clock"

    def alive_sandbox(self, worker: str) -> str:
        return f"{self.ns}/alive/sandbox/{check_chunk(worker, 'worker')}"

    @property
    def alive_sandbox_all(self) -> str:
        return f"{self.ns}/alive/sandbox/*"

    # ---- introspection and replay control
    def node_info(self, name: str) -> str:
        """Queryable of one ready service: its pid, host, role and tokens (``apprentice node list``)."""
        return f"{self.ns}/nodes/{check_chunk(name, 'service')}"

    @property
    def node_info_all(self) -> str:
        return f"{self.ns}/nodes/*"

    @property
    def replay_control(self) -> str:
        """Queryable of a replay: pause, resume, seek, rate, step, status (``apprentice replay-ctl``)."""
        return f"{self.ns}/replay/control"

    # ---- test / benchmark traffic
    def toy(self, name: str) -> str:
        return f"{self.ns}/toy/{check_chunk(name, 'toy')}"

    def bench(self, name: str) -> str:
        return f"{self.ns}/bench/{check_chunk(name, 'bench')}"

    # ---- parsing
    def robot_of(self, key: str) -> str | None:
        """The robot name in ``<ns>/robots/<name>/...``, else None."""
        prefix = f"{self.ns}/robots/"
        if not key.startswith(prefix):
            return None
        rest = key[len(prefix) :]
        return rest.split("/", 1)[0] or None

    def last_chunk(self, key: str) -> str:
        return key.rsplit("/", 1)[-1]


# ---------------------------------------------------------------- ownership
#
# Who may do what with each key: DESIGN.md's rule that every key has one
# owning role, as data. A secure deployment's zenoh ACL is generated from it
# (protocols.acl, ``apprentice acl``) and docs/interfaces.md renders it
# ("Key ownership"). Each row is a key below the namespace, with at most one
# ``{placeholder}``; who may use it is a tuple of entries, each one of
#
# * ``"role"``        - the role, on every instance of the key through one
#                       wildcard expression (``sim`` subscribes ``robots/*/cmd``);
# * ``"{robot}"``,
#   ``"{service}"``   - each instance's own role (robot ``learner``'s controller,
#                       role ``learner``, puts ``robots/learner/cmd``, no other);
# * ``"role@value"``  - the role, on the one instance ``value``
#                       (``learner@expert``: the learner reads ``observer/expert/mdp_state``).
#
# The owner puts a topic, answers a queryable, declares a token; subscribers
# declare subscribers (topics) or liveliness subscribers (tokens); queriers
# query (queryables) or ask which tokens are alive (tokens).

TOPIC = "topic"
QUERYABLE = "queryable"
TOKEN = "token"
KINDS = (TOPIC, QUERYABLE, TOKEN)

ROBOTS: tuple[str, ...] = ("expert", "learner")
"""Robot names of a run; the controller of robot ``R`` runs as role ``R``."""
OBSERVED: tuple[str, ...] = ("expert",)
"""The robots the observer watches (``observer/{target}/...``)."""

ROBOT_KINDS: tuple[str, ...] = ("expert", "learner")
"""What a robot of a team is, by its name: ``expert``, ``expert2``, ``learner``, ``learner_3``, ...
(:func:`robot_kind`). In :data:`KEY_TABLE` an entry naming a kind stands for every robot of that
kind in the team: ``"expert"`` is each expert's controller, ``"observer@expert"`` the observer on
every expert's instance, ``"learner@expert"`` every learner on every expert's instance,
``"learner@learner"`` (a kind on its own kind) each learner on its own instance only, and
``"learner@*learner"`` every learner on every *other* learner's instance, in a team of two learners
or more (learners next to each other act on the observer's estimates of one another)."""
_KIND_NAME = re.compile(r"^(expert|learner)(?:[_-]?[0-9]+)?$")


def robot_kind(name: str) -> str | None:
    """``expert`` or ``learner`` for a robot of that kind by name (``learner2``), else None."""
    m = _KIND_NAME.match(name)
    return m.group(1) if m else None


def robots_of_kind(robots: tuple[str, ...], kind: str) -> tuple[str, ...]:
    """The robots of ``robots`` whose :func:`robot_kind` is ``kind``, in order."""
    return tuple(r for r in robots if robot_kind(r) == kind)


def observed(robots: tuple[str, ...] = ROBOTS) -> tuple[str, ...]:
    """The robots the observer watches in a team: every expert."""
    return robots_of_kind(robots, "expert")


FIXED_ROLES: dict[str, str] = {
    "sim": "the simulator (sim_host): clock, world, robot states; applies commands",
    "sandbox": "a sandbox worker (sim_host.sandbox): sampled episodes in PyBullet",
    "camera": "a rendered camera (sim_host.camera): draws the world from its pose, publishes frames",
    "observer": "the observer (services.nodes.observer): infers the expert's MDP states and trajectories",
    "planner": "the planner (services.nodes.planner): IRL, Bayes-adaptive counts, best response",
    "recorder": "the recorder (services.nodes.recorder): every message under the namespace to MCAP",
    "orchestrator": "the run (apprentice run / the launcher's session / an outside env, services.envs.sim_env): "
    "phases, resets, the clock's start and stop, an agent robot's actions",
    "replay": "a replay of a recording (apprentice replay): republishes recorded keys, answers its control",
    "operator": "a person's tools (apprentice topic, node, replay-ctl): subscribe, list, steer a replay; never put",
    "viewer": "the live Foxglove view (apprentice view): subscribes to every key, never puts or queries one",
    "toy": "toy publishers of tests and benchmarks (services.nodes.toy)",
    "bench": "the wire benchmark's workers (services.bench.wire)",
}
SERVICE_NAMES: dict[str, tuple[str, ...]] = {
    "sim": ("sim", "sim_host"),
    "sandbox": ("sandbox$*",),
    "camera": ("camera$*",),
    "observer": ("observer",),
    "planner": ("planner",),
    "recorder": ("recorder",),
    "replay": ("replay",),
    "viewer": ("viewer",),
    "toy": ("toy$*",),
}
"""The service names (``alive/service/<name>``) each role may declare; a robot's controller
declares ``<robot>`` or ``controller_<robot>``. ``$*`` is zenoh's within-chunk wildcard."""


@dataclass(frozen=True, slots=True)
class KeyUse:
    """One row of the ownership table (:data:`KEY_TABLE`)."""

    key: str
    """Below the namespace, with at most one ``{placeholder}`` chunk."""
    builder: str
    """The :class:`Keys` member that builds it."""
    kind: str
    """``topic`` (put / subscribe), ``queryable`` (answer / query) or ``token`` (liveliness)."""
    owner: str | None
    """The role that puts it, answers it or declares it (an entry, see above); None: no one."""
    subscribe: tuple[str, ...] = ()
    query: tuple[str, ...] = ()
    about: str = ""

    @property
    def placeholder(self) -> str | None:
        found = re.findall(r"\{(\w+)\}", self.key)
        return found[0] if found else None

    def expr(self, ns: str, value: str | None = None) -> str:
        """The key expression under ``ns``: one instance (``value``), or every one (``*``)."""
        ph = self.placeholder
        key = self.key if ph is None else self.key.replace(f"{{{ph}}}", value if value is not None else "*")
        return f"{ns}/{key}"


KEY_TABLE: tuple[KeyUse, ...] = (
    KeyUse(
        "**",
        "all",
        TOPIC,
        None,
        subscribe=("recorder", "operator", "viewer"),
        about="everything: the recorder's (and the operator's tools', the live view's) one subscription",
    ),
    KeyUse(
        "sim/clock",
        "clock",
        TOPIC,
        "sim",
        subscribe=("expert", "learner", "observer", "orchestrator", "camera"),
        about="lockstep tick",
    ),
    KeyUse(
        "sim/world",
        "world",
        TOPIC,
        "sim",
        subscribe=("expert", "learner", "observer", "orchestrator", "camera"),
        about="debris",
    ),
    KeyUse("sim/events", "events", TOPIC, "sim", subscribe=("orchestrator",), about="contacts, sorts, faults"),
    KeyUse(
        "sim/info",
        "info",
        QUERYABLE,
        "sim",
        query=("expert", "learner", "observer", "planner", "camera"),
        about="the map",
    ),
    KeyUse("sim/reset", "reset", QUERYABLE, "sim", query=("orchestrator",), about="reset the world with a seed"),
    KeyUse("sim/control", "control", QUERYABLE, "sim", query=("orchestrator",), about="start / pause / shutdown"),
    KeyUse("sim/sandbox/{worker}", "sandbox", QUERYABLE, "sandbox", query=("planner",), about="one sampled episode"),
    KeyUse(
        "robots/{robot}/state",
        "robot_state",
        TOPIC,
        "sim",
        subscribe=("{robot}", "observer@expert", "observer@*learner", "camera"),
        about="pose, joints, gripper, held debris (the camera draws every robot from it)",
    ),
    KeyUse("robots/{robot}/cmd", "robot_cmd", TOPIC, "{robot}", subscribe=("sim",), about="base, arm, gripper command"),
    KeyUse(
        "robots/{robot}/skill", "robot_skill", TOPIC, "{robot}", subscribe=("orchestrator",), about="MDP action (log)"
    ),
    KeyUse(
        "robots/{robot}/action",
        "robot_action",
        TOPIC,
        "orchestrator@learner",
        subscribe=("learner@learner",),
        about="the learner's next MDP action when it runs as an agent of an outside env (robots.agent)",
    ),
    KeyUse(
        "robots/{robot}/decision",
        "robot_decision",
        TOPIC,
        "learner@learner",
        subscribe=("orchestrator@learner",),
        about="the learner, as an agent, waits for its next action at this MDP state",
    ),
    KeyUse(
        "sensors/{camera}/image",
        "camera_image",
        TOPIC,
        "camera",
        subscribe=("observer",),
        about="a rendered frame with its calibration (the observer's --source camera)",
    ),
    KeyUse(
        "observer/{target}/mdp_state",
        "mdp_state",
        TOPIC,
        "observer",
        subscribe=("learner@expert", "learner@*learner", "sim", "orchestrator@expert"),
        about="the watched robot's MDP state (the sim waits for it in lockstep)",
    ),
    KeyUse(
        "observer/{target}/trajectory",
        "trajectory",
        TOPIC,
        "observer",
        subscribe=("planner@expert",),
        about="inferred (state, action) pairs",
    ),
    KeyUse(
        "observer/{target}/trajectory",
        "trajectory",
        QUERYABLE,
        "observer",
        query=("orchestrator@expert",),
        about="the trajectory so far",
    ),
    KeyUse("planner/reward", "planner_reward", TOPIC, "planner", about="reward estimate"),
    KeyUse("planner/counts", "planner_counts", TOPIC, "planner", about="transition counts"),
    KeyUse("planner/policy", "planner_policy", TOPIC, "planner", subscribe=("learner",), about="best response"),
    KeyUse(
        "planner/policy/{robot}",
        "planner_team_policy",
        TOPIC,
        "planner",
        subscribe=("learner@learner",),
        about="a team learner's best response over its neighbourhood (its own only)",
    ),
    KeyUse("planner/request", "planner_request", QUERYABLE, "planner", query=("orchestrator",), about="run a stage"),
    KeyUse("run/phase", "run_phase", TOPIC, "orchestrator", subscribe=("observer",), about="phase changes"),
    KeyUse("run/result", "run_result", TOPIC, "orchestrator", about="per-trial results"),
    KeyUse(
        "alive/service/{service}",
        "alive_service",
        TOKEN,
        "{service}",
        subscribe=("orchestrator", "operator", "sim"),
        query=("orchestrator", "operator", "sim"),
        about="a service is ready (a host's launcher watches them as operator; the sim asks who is there, and "
        "checks a robot's binding when one appears)",
    ),
    KeyUse(
        "stacks/*/alive/service/*",
        "stack_services_all",
        TOKEN,
        None,
        subscribe=("orchestrator",),
        about="every stack's services (run --stacks remote); each stack's namespace has its own rules",
    ),
    KeyUse(
        "alive/controller/{robot}",
        "alive_controller",
        TOKEN,
        "{robot}",
        subscribe=("sim",),
        query=("operator",),
        about="a controller takes part in lockstep",
    ),
    KeyUse(
        "alive/clock",
        "alive_clock",
        TOKEN,
        "sim",
        subscribe=("expert", "learner"),
        query=("operator",),
        about="the clock runs",
    ),
    KeyUse(
        "alive/observer/{target}",
        "alive_observer",
        TOKEN,
        "observer",
        subscribe=("sim", "learner@expert", "learner@*learner"),
        query=("operator",),
        about="an observer takes part in lockstep",
    ),
    KeyUse(
        "alive/sandbox/{worker}",
        "alive_sandbox",
        TOKEN,
        "sandbox",
        query=("planner", "operator"),
        about="a sandbox worker",
    ),
    KeyUse(
        "nodes/{service}",
        "node_info",
        QUERYABLE,
        "{service}",
        query=(
            "orchestrator",
            "operator",
            "sim",
            "planner@observer",
            "learner@planner",
            "learner@observer",
            *(f"{who}@{sim}" for who in ("expert", "learner", "observer") for sim in SERVICE_NAMES["sim"]),
        ),
        about="a ready service's pid, host, role, tokens and what it refused (the sim: who holds a controller "
        "token; the planner: which session is the observer's; the learner: the planner's and the observer's; the "
        "controllers and the observer: the sim's)",
    ),
    KeyUse(
        "replay/control",
        "replay_control",
        QUERYABLE,
        "replay",
        query=("orchestrator", "operator"),
        about="pause / resume / seek / rate / step a replay",
    ),
    KeyUse("toy/{toy}", "toy", TOPIC, "toy", about="test traffic"),
    KeyUse("bench/{bench}", "bench", TOPIC, "bench", subscribe=("bench",), about="benchmark traffic (own hub)"),
)
"""Every key of the key space: who owns it, who may subscribe, who may query."""

OWNER_OP = {TOPIC: "put", QUERYABLE: "answer", TOKEN: "token"}
SUBSCRIBE_OP = {TOPIC: "subscribe", TOKEN: "watch"}
QUERY_OP = {QUERYABLE: "query", TOKEN: "liveliness_query"}
OPS = ("put", "subscribe", "answer", "query", "token", "watch", "liveliness_query")
"""What a :class:`Grant` allows: put a topic, subscribe to it; answer a queryable, query it;
declare a liveliness token, subscribe to tokens (``watch``), ask which are alive."""


@dataclass(frozen=True, slots=True, order=True)
class Grant:
    """Role ``role`` may do ``op`` on every key that ``key`` (a key expression) includes."""

    role: str
    op: str
    key: str


def roles(robots: tuple[str, ...] = ROBOTS) -> dict[str, str]:
    """Every role of a deployment and what runs as it (one zenoh user name each)."""
    clash = sorted(set(robots) & set(FIXED_ROLES))
    if clash:
        raise ValueError(f"robot name {clash[0]!r} is also the name of a role; choose another")
    fixed = list(FIXED_ROLES.items())
    out = dict(fixed[:2])  # sim, sandbox, then the robots, then the services
    for r in robots:
        out[check_chunk(r, "robot")] = f"the controller of robot {r} (robots.controller --robot {r})"
    out.update(fixed[2:])
    out.update(extension_roles(robots))
    return out


def service_names(robots: tuple[str, ...] = ROBOTS, *, extensions: bool = True) -> dict[str, tuple[str, ...]]:
    """The ``alive/service/<name>`` names each role may declare (``extensions``: with those of
    outside packages' roles)."""
    out = dict(SERVICE_NAMES)
    for r in robots:
        out[r] = (r, f"controller_{r}")
    if extensions:
        out.update(extension_service_names())
    return out


def role_of_service(name: str, robots: tuple[str, ...] = ROBOTS) -> str | None:
    """The role whose ``alive/service/<name>`` token ``name`` is (:func:`service_names`), else None.
    The tree's own names are matched first, so that a broken outside package fails only its own
    services' lookups."""
    for own in (True, False):
        table = service_names(robots, extensions=False) if own else extension_service_names()
        for role, names in table.items():
            for pattern in names:
                if re.fullmatch(re.escape(pattern).replace(re.escape("$*"), "[^/]*"), name):
                    return role
    return None


def _instances(row: KeyUse, robots: tuple[str, ...]) -> list[tuple[str, str]]:
    """(value, role it belongs to) of a row whose entries say ``{placeholder}``."""
    if row.placeholder == "robot":
        return [(r, r) for r in robots]
    if row.placeholder == "service":
        return [(name, role) for role, names in service_names(robots).items() for name in names]
    raise ValueError(f"{row.key}: {{{row.placeholder}}} has no per-role instances")


def _resolve(entry: str, row: KeyUse, ns: str, robots: tuple[str, ...]) -> list[tuple[str, str]]:
    """(role, key expression) pairs of one access entry of ``row``; a robot kind stands for
    every robot of that kind in ``robots`` (:data:`ROBOT_KINDS`)."""
    if entry.startswith("{"):
        if entry != f"{{{row.placeholder}}}":
            raise ValueError(f"{row.key}: entry {entry!r} does not name the key's placeholder")
        return [(role, row.expr(ns, value)) for value, role in _instances(row, robots)]
    role, _, value = entry.partition("@")
    if value and row.placeholder is None:
        raise ValueError(f"{row.key}: entry {entry!r} names an instance of a key without one")
    who = _kind_or_name(role, robots)
    if not value:
        return [(r, row.expr(ns)) for r in who]
    if role == value and role in ROBOT_KINDS:  # each robot of the kind on its own instance
        return [(r, row.expr(ns, r)) for r in who]
    if value.startswith("*"):  # a team's learners watch one another: only when it has two or more
        of_kind = robots_of_kind(robots, value[1:])
        return [(r, row.expr(ns, v)) for r in who for v in of_kind if v != r] if len(of_kind) > 1 else []
    return [(r, row.expr(ns, v)) for r in who for v in _kind_or_name(value, robots)]


def _kind_or_name(name: str, robots: tuple[str, ...]) -> tuple[str, ...]:
    """The robots of kind ``name`` when it is a kind (none when the team has no robot of it: a
    team of experts alone grants nothing to learners); else ``name`` itself, a fixed role."""
    if name in ROBOT_KINDS:
        return robots_of_kind(robots, name)
    return (name,)


def key_grants(namespaces: tuple[str, ...] = (DEFAULT_NS,), robots: tuple[str, ...] = ROBOTS) -> tuple[Grant, ...]:
    """What :data:`KEY_TABLE` allows each role, as key expressions under each namespace."""
    known = roles(robots)
    out: set[Grant] = set()
    for ns in namespaces:
        check_namespace(ns)
        for row in (*KEY_TABLE, *extension_rows()):
            uses: list[tuple[str, tuple[str, ...]]] = []
            if row.owner is not None:
                uses.append((OWNER_OP[row.kind], (row.owner,)))
            if row.subscribe:
                uses.append((SUBSCRIBE_OP[row.kind], row.subscribe))
            if row.query:
                uses.append((QUERY_OP[row.kind], row.query))
            for op, entries in uses:
                for entry in entries:
                    for role, key in _resolve(entry, row, ns, robots):
                        if role not in known:
                            raise ValueError(f"{row.key}: unknown role {role!r}")
                        out.add(Grant(role, op, key))
    return tuple(sorted(out))


# ---------------------------------------------------------------- key-table rows of other packages

KEYS_GROUP = "apprentice.keys"
"""Entry-point group of outside key-table rows: each entry names a :class:`KeyExtension` (or a
function returning one), ``pkg.module:NAME`` (docs/extending.md)."""


class KeyExtensionError(UsageError):
    """An outside package's key-table rows do not load or would change what the table grants."""


@dataclass(frozen=True, slots=True)
class KeyExtension:
    """What an outside package adds to the key table: its roles, its keys, its services' names.

    Its rows are checked so that it can only add: a row on a key of its own (a first chunk no
    row of :data:`KEY_TABLE` uses, no wildcard) may be owned by one of its roles and read by any
    role; a row on a key of the table (``sim/clock``) owns nothing and names only its own roles,
    so that it lets them read what the table has, and takes nothing from any other role."""

    roles: Mapping[str, str]
    """Role name -> what runs as it (one zenoh user each, as :data:`FIXED_ROLES`)."""
    rows: tuple[KeyUse, ...]
    services: Mapping[str, tuple[str, ...]] = field(default_factory=dict)
    """Role -> the ``alive/service/<name>`` names it may declare; default: the role's own name."""


def check_extension(where: str, ext: KeyExtension, core_roles: set[str], taken: set[str]) -> None:
    """Refuse (:class:`KeyExtensionError`, naming ``where``) rows that would change what the table grants."""
    own = set(ext.roles)
    for role in own:
        try:
            check_chunk(role, f"{where}: role")
        except ValueError as e:
            raise KeyExtensionError(str(e)) from None
        if role in core_roles or role in taken:
            raise KeyExtensionError(f"{where}: role {role!r} exists already")
    for row in ext.rows:
        _check_extension_row(f"{where}: {row.key}", row, own)
    for role in ext.services:
        if role not in own:
            raise KeyExtensionError(f"{where}: services of {role!r}, not one of the package's roles")


def _check_extension_row(where: str, row: KeyUse, own: set[str]) -> None:
    if row.kind not in KINDS:
        raise KeyExtensionError(f"{where}: kind {row.kind!r} is not one of {', '.join(KINDS)}")
    kinds = {r.kind for r in KEY_TABLE if r.key == row.key}
    if kinds:
        named = {e.partition("@")[0] for e in (*row.subscribe, *row.query, *([row.owner] if row.owner else []))}
        if row.kind not in kinds:
            raise KeyExtensionError(f"{where}: the table's key is of another kind than {row.kind!r}")
        if row.owner is not None or not named <= own:
            why = "a row on the table's key owns nothing and names only the package's roles"
            raise KeyExtensionError(f"{where}: {why}")
        return
    firsts = {r.key.split("/")[0] for r in KEY_TABLE}
    if "*" in row.key or row.key.split("/")[0] in firsts:
        why = f"a new key starts with a chunk of its own (not {', '.join(sorted(firsts))}) and has no wildcard"
        raise KeyExtensionError(f"{where}: {why}")
    if row.owner is not None and row.owner.partition("@")[0] not in own:
        raise KeyExtensionError(f"{where}: owner {row.owner!r} is not one of the package's roles")


@functools.cache
def key_extensions() -> tuple[KeyExtension, ...]:
    """Every :class:`KeyExtension` named in entry-point group ``apprentice.keys``, loaded once per
    process and checked (:class:`KeyExtension`); one that does not load or check is a :class:`KeyExtensionError`
    naming its entry point."""
    out: list[KeyExtension] = []
    taken: set[str] = set()
    core_roles = set(FIXED_ROLES) | set(ROBOTS)
    for ep in sorted(entry_points(group=KEYS_GROUP), key=lambda e: (e.name, e.value)):
        where = f"entry point {KEYS_GROUP} {ep.name} = {ep.value}"
        try:
            obj = ep.load()
            ext = obj() if callable(obj) else obj
        except Exception as e:  # an outside module: any error it raises is its own
            raise KeyExtensionError(f"{where}: {type(e).__name__}: {e}") from None
        if not isinstance(ext, KeyExtension):
            raise KeyExtensionError(f"{where}: a {type(ext).__name__}, not a protocols.keys.KeyExtension")
        check_extension(where, ext, core_roles, taken)
        taken |= set(ext.roles)
        out.append(ext)
    return tuple(out)


def extension_rows() -> tuple[KeyUse, ...]:
    """The rows outside packages add to :data:`KEY_TABLE`."""
    return tuple(row for ext in key_extensions() for row in ext.rows)


def extension_roles(robots: tuple[str, ...] = ROBOTS) -> dict[str, str]:
    """The roles outside packages add (a robot of the same name is refused)."""
    out: dict[str, str] = {}
    for ext in key_extensions():
        for role, what in ext.roles.items():
            if role in robots:
                raise KeyExtensionError(f"robot name {role!r} is also the name of a role; choose another")
            out[role] = what
    return out


def extension_service_names() -> dict[str, tuple[str, ...]]:
    """The ``alive/service/<name>`` names of the roles outside packages add."""
    return {role: tuple(ext.services.get(role, (role,))) for ext in key_extensions() for role in ext.roles}
