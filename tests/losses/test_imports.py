import subprocess
import sys


def test_importing_the_losses_does_not_import_peft():
    # peft costs seconds of import time; the loss needs it only for a model that already has adapters
    code = "import sys, explorevla_rl.losses; print('peft' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
