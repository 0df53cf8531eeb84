"""Training on a tiny data set, then shipping the result with its model card (perception.train, perception.ship)."""

import json

import pytest

from cell.errors import CellError
from perception.ship import ship
from perception.train import train
from perception.weights import load_weights
from sim_backend.datagen import DatagenSpec, run_datagen

pytestmark = pytest.mark.sim


def test_a_trained_network_ships_with_weights_card_and_evaluation(tmp_path):
    data = tmp_path / "pga-test"
    run_datagen(DatagenSpec(kind="pga", seed=5, scenes=2, scenes_per_shard=2, objects_min=2, objects_max=4), data,
                workers=1, progress=False)
    out = tmp_path / "train"
    card = train("pga", str(data), str(data), out, epochs=1, seed=0, progress=False, pos_weight=1.0,
                 argv=["pga", "--data", str(data), "--pos-weight", "1"])
    assert card["pos_weight"] == 1.0 and (out / "pgas_net.pt").is_file()
    models = tmp_path / "models"
    shipped = ship("pga", out, [str(data)], ["python -m sim_backend.datagen pga --scenes 2"], note="Tiny test run.",
                   models=models)
    assert (models / "pgas_net.pt").read_bytes() == (out / "pgas_net.pt").read_bytes()
    load_weights(models / "pgas_net.pt", "pgas_net")
    on_disk = json.loads((models / "pgas_net.card.json").read_text())
    assert on_disk["evaluation"]["pga-test"]["n"] == on_disk["evaluation"]["pga-test"]["confusion"]["tp"] + \
        sum(on_disk["evaluation"]["pga-test"]["confusion"][k] for k in ("fp", "fn", "tn"))
    assert on_disk["data_commands"] == ["python -m sim_backend.datagen pga --scenes 2"]
    assert "--pos-weight 1" in on_disk["command"]
    md = (models / "pgas_net.card.md").read_text()
    assert "python -m sim_backend.datagen pga --scenes 2" in md and "Tiny test run." in md
    assert "the accuracy goal of 97%" in md and shipped["evaluation"]["pga-test"]["accuracy"] is not None
    assert (models / "pgas_net.evaluation.png").stat().st_size > 0


def test_shipping_without_a_training_run_names_the_fix(tmp_path):
    with pytest.raises(CellError, match="perception.train contacts"):
        ship("contacts", tmp_path, [str(tmp_path)], models=tmp_path / "models")
