"""The one error type of the scene I/O: a damaged, foreign or too-new scene file.

Example:
    >>> from explorevla_rl.scenes.errors import SceneFormatError
    >>> err = SceneFormatError("logs/a.mcap", "chunk CRC mismatch", offset=1234, record="chunk 2",
    ...                        hint="run `explorevla-rl scenes check logs/a.mcap --salvage OUT`")
    >>> isinstance(err, ValueError), err.offset
    (True, 1234)
    >>> print(err)
    logs/a.mcap: chunk CRC mismatch (chunk 2, byte offset 1234). What to do: run `explorevla-rl ...
"""

from __future__ import annotations

import os

SALVAGE_HINT = (
    "run `explorevla-rl scenes check {file} --salvage OUT_DIR` to copy every intact chunk into a "
    "new file, or regenerate the log"
)


class SceneFormatError(ValueError):
    """A scene file or scene that cannot be read as written.

    Attributes:
        file: the file (``str``), or ``None`` for a scene not yet in a file.
        problem: what is wrong, in words.
        offset: byte offset of the damaged record in ``file`` (``None`` when unknown).
        record: which record or scene (e.g. ``"chunk 3"``, ``"scene 'tok'"``).
        hint: what to do about it.

    Example:
        >>> import pickle, tempfile
        >>> from explorevla_rl.scenes.mcap_io import write_log
        >>> from explorevla_rl.scenes.scene import Scene
        >>> scene = Scene.blank(token="tok")
        >>> scene.ego_pose = scene.ego_pose.float()  # the format stores float64 poses
        >>> try:
        ...     write_log(os.path.join(tempfile.mkdtemp(), "a.mcap"), [scene], log_name="a")
        ... except SceneFormatError as err:
        ...     error = err
        >>> error.problem, error.record, error.hint
        ("field 'ego_pose' has dtype torch.float32, the format stores torch.float64", "scene 'tok'",
         'convert it with .to(torch.float64)')
        >>> str(pickle.loads(pickle.dumps(error))) == str(error)  # intact through DataLoader workers
        True
    """

    def __init__(
        self,
        file: str | os.PathLike | None,
        problem: str,
        *,
        offset: int | None = None,
        record: str | None = None,
        hint: str | None = None,
    ) -> None:
        self.file = None if file is None else str(file)
        self.problem = problem
        self.offset = offset
        self.record = record
        self.hint = hint
        where = [part for part in (record, None if offset is None else f"byte offset {offset}") if part]
        text = f"{self.file}: {problem}" if self.file is not None else problem
        if where:
            text += f" ({', '.join(where)})"
        if hint:
            text += f". What to do: {hint}"
        super().__init__(text)

    def __reduce__(self):  # keep the keyword-only fields through pickling (DataLoader workers)
        return (_rebuild, (self.file, self.problem, self.offset, self.record, self.hint))


def _rebuild(file, problem, offset, record, hint) -> SceneFormatError:
    return SceneFormatError(file, problem, offset=offset, record=record, hint=hint)
