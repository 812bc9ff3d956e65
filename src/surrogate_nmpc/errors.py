"""The library's exceptions: one base class, so the CLI can print any of them as one line."""


class SurrogateNMPCError(Exception):
    """Base of every error the library raises on purpose."""


def first_line(exc: BaseException) -> str:
    """The first non-empty line of an exception's message ('' when it has none): what a one-line
    message quotes of an error raised by something else (a solver, an exporter)."""
    return next((line.strip() for line in str(exc).splitlines() if line.strip()), "")


class ConfigError(SurrogateNMPCError):
    """A configuration value is missing, of the wrong type or out of range."""


class UnknownPluginError(ConfigError):
    """A component name that no registered plugin provides."""


class UnavailablePluginError(SurrogateNMPCError):
    """A registered component whose dependencies are missing on this machine."""


class IncompatibleCombinationError(ConfigError):
    """Components that cannot work together (e.g. OMLT constraints on a CasADi backend)."""


class PluginRegistrationError(SurrogateNMPCError):
    """Two components registered under one name, or a hook returned something that is not a component."""


class SolveError(SurrogateNMPCError):
    """The NLP solver failed and the controller was told not to carry on."""


class PlantSimulationError(SurrogateNMPCError):
    """The plant simulator failed or produced a non-finite state."""


class ModelFileError(SurrogateNMPCError):
    """A stored surrogate is malformed or does not match the plant."""


class NotBoundError(SurrogateNMPCError):
    """A surrogate used before `bind(plant)` loaded its model."""


class UnsupportedExpressionError(SurrogateNMPCError):
    """A Pyomo expression the library cannot translate or read, named with the component it came from."""


class UnsupportedModelError(SurrogateNMPCError):
    """A built model a backend cannot solve as it stands: not one active objective, a grey box with an
    objective, external equations whose sparsity pattern changed between evaluations."""


class UnsupportedNetworkError(SurrogateNMPCError):
    """A network (an ONNX graph, a torch module) that the layer description cannot hold: an operator or
    module it does not read, a skip connection, inputs or outputs that do not fit the plant."""


class FormulationMismatchError(SurrogateNMPCError):
    """An algebraic formulation does not reproduce the network it was built from."""


class TrainingError(SurrogateNMPCError):
    """Training produced no usable model (stopped before one epoch gave a finite loss)."""


class OutputInUseError(SurrogateNMPCError):
    """Another process is writing into the same output folder (it holds the folder's lock)."""


class RecordError(SurrogateNMPCError):
    """A run's records on disk are unreadable or inconsistent (e.g. a line altered in the middle)."""


class ProblemTooLargeError(SurrogateNMPCError):
    """A problem whose build would not fit in memory: refused before it is built, or when memory ran out."""


class PhysicsMismatchError(SurrogateNMPCError):
    """What a transcription constrains is not the plant's own step residual (e.g. a spatial derivative
    stated in the other direction): refused at build time, naming the field and node."""


class ControllerInputError(SurrogateNMPCError, ValueError):
    """A value given to `Controller.step` (a measured state, a setpoint, a previous input) of the wrong
    shape or not finite; the message names the shape and the names expected."""


class DiskFullError(SurrogateNMPCError):
    """A write failed for want of space (ENOSPC) or quota (EDQUOT); the message names the folder and
    what was kept (the earlier file, the steps recorded so far)."""


class ExistingOutputError(ConfigError):
    """A write target already holds a result that was not asked to be replaced. The message names
    the Python keyword (`overwrite=True`); `cli_message` names the command-line flags instead
    (`out_flag`: the one that chooses the target; None where the command has none)."""

    def __init__(self, held: str, resume: str | None = None, out_flag: str | None = "--out"):
        self.held, self.resume, self.out_flag = held, resume, out_flag
        super().__init__(self._message(lambda name: f"{name}=True", out_flag and "another path"))

    def cli_message(self) -> str:
        return self._message(lambda name: f"--{name}", self.out_flag and f"another {self.out_flag}")

    def _message(self, option, elsewhere: str | None) -> str:
        ways = [f"pass {option('overwrite')} to replace it"]
        if self.resume:
            ways.append(f"{option('resume')} to {self.resume}")
        if elsewhere:
            ways.append(f"or choose {elsewhere}")
        return f"{self.held}: {', '.join(ways)}"


class ControllerInUseError(SurrogateNMPCError, RuntimeError):
    """`Controller.step` (or `reset`) called while another call on the same controller is running
    (another thread, or a callback inside the step): a controller is one loop's state, stepped one
    call at a time."""
