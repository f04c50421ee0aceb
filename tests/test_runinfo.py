"""run.json's `device_kind`: what decides how a machine's products round."""

import torch

from td3lab.train import runinfo

SAPPHIRE_RAPIDS = """processor\t: 0
vendor_id\t: GenuineIntel
cpu family\t: 6
model\t\t: 143
model name\t: Intel(R) Xeon(R) Platinum 8481C
flags\t\t: fpu sse2 avx avx2 avx512f avx512_bf16 amx_bf16 amx_tile

processor\t: 1
vendor_id\t: GenuineIntel
cpu family\t: 6
model\t\t: 143
flags\t\t: fpu sse2 avx avx2 avx512f avx512_bf16 amx_bf16 amx_tile
"""


def test_the_device_kind_names_the_cpu_and_its_vector_instructions(tmp_path, monkeypatch):
    cpuinfo = tmp_path / "cpuinfo"
    monkeypatch.setattr(runinfo, "CPUINFO", str(cpuinfo))
    cpuinfo.write_text(SAPPHIRE_RAPIDS)
    want = "GenuineIntel family 6 model 143: avx2 avx512f avx512_bf16 amx_bf16"
    assert runinfo.device_kind(torch.device("cpu")) == want
    cpuinfo.write_text(SAPPHIRE_RAPIDS.replace(" avx2 avx512f avx512_bf16 amx_bf16 amx_tile", ""))
    assert runinfo.device_kind(torch.device("cpu")).endswith("model 143: no AVX2")
    cpuinfo.unlink()
    assert runinfo.device_kind(torch.device("cpu")) is None


def test_a_run_resumed_on_another_kind_of_machine_lists_both(tmp_path, reference):
    """run.json's device_kinds: the kinds that trained the run, first to last. One that a
    stranger's run.json fills with anything else is started again from this machine's."""
    import json
    import shutil

    from conftest import run_cli

    from td3lab.runfolder import layout

    here = runinfo.device_kind(torch.device("cpu"))
    assert layout.read_status(reference).get("device_kinds") == [here]
    for before, after in (
        (["Elsewhere family 1 model 2: avx2"], ["Elsewhere family 1 model 2: avx2", here]),
        ([{"import": "os"}] * 3, [here]),
    ):
        run = tmp_path / f"run{len(after)}"
        shutil.copytree(reference, run)
        for step in layout.list_checkpoints(run)[1:]:  # resume from the first checkpoint
            step.unlink()
        status = json.loads((run / "run.json").read_text())
        (run / "run.json").write_text(json.dumps({**status, "device_kinds": before}))
        r = run_cli("train", "--resume", str(run))
        assert r.returncode == 0, r.stderr
        assert layout.read_status(run).get("device_kinds") == after
