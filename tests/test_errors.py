"""Every error synthgen reports to its user is a SynthgenError; the CLI turns it into one line and its exit code."""

import pytest

from synthgen import cli
from synthgen.generate.backgrounds import BackgroundError
from synthgen.blender_scenes.blend import SceneError
from synthgen.cli.args import ArgError
from synthgen.generate.config import RecipeError
from synthgen.errors import SynthgenError
from synthgen.generate.executor import WorkerError
from synthgen.models import ModelError
from synthgen.generate.ray_executor import RayNotInstalled, WorkerLost
from synthgen.generate.render import DeviceError
from synthgen.generate.sampling import SamplingError
from synthgen.dataset.shards import OutputError, OutputLocked

USER_ERRORS = {RecipeError: ValueError, ModelError: ValueError, BackgroundError: ValueError,
               SamplingError: RuntimeError, DeviceError: RuntimeError, SceneError: RuntimeError,
               OutputError: RuntimeError, OutputLocked: RuntimeError, WorkerError: RuntimeError,
               WorkerLost: RuntimeError, RayNotInstalled: ImportError, ArgError: Exception}


@pytest.mark.parametrize("error, builtin_base", USER_ERRORS.items(), ids=lambda c: getattr(c, "__name__", ""))
def test_user_errors_derive_from_synthgen_error_and_keep_their_builtin_base(error, builtin_base):
    assert issubclass(error, SynthgenError) and issubclass(error, builtin_base)


def test_bad_input_exits_2_and_failed_worker_exits_1():
    assert RecipeError.exit_code == OutputLocked.exit_code == RayNotInstalled.exit_code == 2
    assert WorkerError.exit_code == WorkerLost.exit_code == 1


@pytest.mark.parametrize("error, code", [(SceneError("no support surface"), 2), (WorkerLost("worker 0 killed"), 1)])
def test_render_prints_one_line_and_exits_with_the_error_code(monkeypatch, capsys, error, code):
    def fail(cfg):
        raise error

    monkeypatch.setattr("synthgen.generate.render.render_dataset", fail)
    assert cli.main(["render", "recipe=linemod", "num_images=1"]) == code
    assert capsys.readouterr().err == f"synthgen: error: {error}\n"
