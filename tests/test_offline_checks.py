"""plots/offline_checks.py: Q against Monte-Carlo returns and IQL's learned std, on offline checkpoints."""
import sys

import numpy as np
import pytest
import torch

from conftest import ROOT, tiny_args

sys.path.insert(0, str(ROOT / "plots"))
import offline_checks  # noqa: E402


def rewrite_offline(run_dir, edit):
    """offline.pt with edit(agent_state) applied: weights whose checks have a known answer."""
    path = run_dir / "offline.pt"
    checkpoint = torch.load(path, map_location="cpu", weights_only=False)
    edit(checkpoint["agent"])
    torch.save(checkpoint, path)


def test_q_check_reads_the_checkpoints_critic_against_the_datas_mc_returns(tmp_path, pointmaze_data):
    import cql
    import data

    run_dir = cql.main(tiny_args(cql, tmp_path, "off", online_steps=0))

    def constant_q(state):  # every member's head: weights 0, bias 3.5, so Q(s, a) = 3.5 everywhere
        heads = [k for k in state["critic"] if k.endswith("weight")][-1], [k for k in state["critic"]
                                                                           if k.endswith("bias")][-1]
        state["critic"][heads[0]].zero_()
        state["critic"][heads[1]].fill_(3.5)

    rewrite_offline(run_dir, constant_q)
    row = offline_checks.q_check(run_dir, offline_checks.load_offline_agent(run_dir))
    offline = data.load_dataset("pointmaze-umaze", None)
    returns = data.mc_returns(offline.rewards, offline.trajectory_ends, 0.99,
                              data.get_task("pointmaze-umaze").sparse_negative_reward)
    assert row["algo"] == "cql" and row["rows"] == len(offline)
    assert row["mc_return"] == pytest.approx(float(returns.mean()), rel=1e-6)
    assert row["q_data"] == pytest.approx(3.5) and row["q_pi"] == pytest.approx(3.5)
    assert row["q_minus_mc"] == pytest.approx(3.5 - float(returns.mean()), rel=1e-5)
    assert row["share_q_below_mc"] == pytest.approx(float((3.5 < returns).mean()))
    assert np.isnan(row["corr_q_mc"])  # a constant Q has no correlation with anything
    before = offline.rewards == data.get_task("pointmaze-umaze").sparse_negative_reward
    assert row["rows_before_success"] == before.sum() > 0
    assert row["q_minus_mc_before"] == pytest.approx(3.5 - float(returns[before].mean()), rel=1e-5)


def test_std_check_reads_iqls_learned_std_against_the_datas_spread(tmp_path, pointmaze_data, capsys):
    import data
    import iql

    run_dir = iql.main(tiny_args(iql, tmp_path, "off", online_steps=0, std_parameterization="uniform"))
    rewrite_offline(run_dir, lambda state: state["actor"]["log_std"].fill_(float(np.log(0.3))))
    row = offline_checks.std_check(run_dir, offline_checks.load_offline_agent(run_dir))
    offline = data.load_dataset("pointmaze-umaze", None)
    assert row["learned_std"] == pytest.approx(0.3, rel=1e-4) and row["learned_std_max"] == pytest.approx(0.3, rel=1e-4)
    assert row["data_action_std"] == pytest.approx(float(offline.actions.std(0).mean()), rel=1e-5)
    offline_checks.main([str(run_dir), "-o", str(tmp_path / "checks.csv")])
    assert "| iql | 0 | 0.3 |" in capsys.readouterr().out
    assert (tmp_path / "checks.csv").read_text().startswith("check,run,algo,seed")


def test_a_directory_without_an_offline_checkpoint_is_refused_in_one_line(tmp_path):
    (tmp_path / "config.json").write_text('{"algo": "cql", "env": "pen-binary"}')
    with pytest.raises(SystemExit, match="no offline.pt"):
        offline_checks.main([str(tmp_path)])
    with pytest.raises(SystemExit, match="no readable config.json"):
        offline_checks.main([str(tmp_path / "nowhere")])
    (tmp_path / "offline.pt").write_bytes(b"PK\x03\x04 cut short")
    with pytest.raises(SystemExit, match="offline.pt is not a readable checkpoint"):
        offline_checks.main([str(tmp_path)])


def test_an_offline_checkpoint_with_nan_weights_is_refused(tmp_path, pointmaze_data):
    import cql

    run_dir = cql.main(tiny_args(cql, tmp_path, "off", online_steps=0))
    rewrite_offline(run_dir, lambda state: next(iter(state["critic"].values())).view(-1)[0].fill_(float("nan")))
    with pytest.raises(SystemExit, match=r"offline.pt: 1 of the agent's tensors hold NaN or inf \(critic\."):
        offline_checks.main([str(run_dir)])
