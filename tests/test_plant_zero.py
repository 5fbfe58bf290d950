"""Robots that move as the model (no [plant], or every imperfection zero) give today's runs bit
for bit: sha256 digests of the trajectories of the four built-ins, taken before the plant
existed (commit ada240e), under four link settings, through the centralized step and the agents."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from trailerflock import scenario as S
from trailerflock.experiment import inprocess
from trailerflock.scenario.plant_fields import PLANT_FIELDS

KEYS = ("t", "state", "sigma", "lyapunov", "clearance", "peer_age")
CASES = {
    "predict": {},
    "hold_d1": {"peer_model": "hold", "delay": 0.1},
    "predict_d1_drop": {"peer_model": "predict", "delay": 0.1, "drop": 0.1, "seed": 3},
    "compensate_d2_jitter": {
        "peer_model": "compensate", "delay": 0.2, "jitter": 0.1, "drop": 0.1, "seed": 1,
    },
}
GOLDEN = {
    "arrowhead/predict/central":
        "e7577152a5fa2de3f39cd30a2a3d117d2fbb008a22f1a5b08113aaecd8552483",
    "arrowhead/predict/agents":
        "e7577152a5fa2de3f39cd30a2a3d117d2fbb008a22f1a5b08113aaecd8552483",
    "arrowhead/hold_d1/agents":
        "cdea85ac7df097f75be99a7c4d516c7a1115bf845871644208a37c580b056ca7",
    "arrowhead/predict_d1_drop/agents":
        "23e93fb748a240064ba072ef0cebf66e557f0ab0c11647b030194ec165bc2f96",
    "arrowhead/compensate_d2_jitter/agents":
        "fe74be5771a0374fd2646fc99cafdec196ea5186f3df4ee410cdd942a243a54d",
    "double_platoon/predict/central":
        "1afb470135bb5689b0c5493c76964fbd124f86f8c9e22f144d23c9eacfd12dd1",
    "double_platoon/predict/agents":
        "1afb470135bb5689b0c5493c76964fbd124f86f8c9e22f144d23c9eacfd12dd1",
    "double_platoon/hold_d1/agents":
        "97225c3d5d80cc034452b0d4e603c530ac99a50f868c4fa32279ee99c5dce4a0",
    "double_platoon/predict_d1_drop/agents":
        "bd758d200b5b01f5d0dd63c4627a8a169b98097166b941943aaa213c87b62873",
    "double_platoon/compensate_d2_jitter/agents":
        "08e340e89b744ce9e2b9f34c96dd52257942bc8a81ed28d5229e6031c89c4184",
    "line/predict/central":
        "35d7370f4924aff6d4faff203f6bec5e64aa6df288dce0dd22531ca730de8d3e",
    "line/predict/agents":
        "35d7370f4924aff6d4faff203f6bec5e64aa6df288dce0dd22531ca730de8d3e",
    "line/hold_d1/agents":
        "763059d373f968deb2c46c9b8aff6b7353f65914670a6598580581776bc14570",
    "line/predict_d1_drop/agents":
        "103a9dace0acd9cf0837ccf64de39980f3886166a6823c86b0ee2168e9cdb418",
    "line/compensate_d2_jitter/agents":
        "9035178975e84b5df9a928575d594250c0695c6c18b9142ba308a2a8479de8ee",
    "column/predict/central":
        "f265ef99d0880373064cefba7f84719513e7259d4e1b0eb1e8277dbb33db8d43",
    "column/predict/agents":
        "f265ef99d0880373064cefba7f84719513e7259d4e1b0eb1e8277dbb33db8d43",
    "column/hold_d1/agents":
        "a64bb5f23a49e6eccf450f03bd08d5acc8f14a5411dcdbf6d7473da47f679b25",
    "column/predict_d1_drop/agents":
        "9df754c4d5b518aeac34f021af30a7a547cd0cd30c29f3b0085baf813efba007",
    "column/compensate_d2_jitter/agents":
        "eb654f8d4b54cc3f996a13dbc771f1a05e242825b624ea8e8fcd0ac9308051ea",
}
GOLDEN_LONG = {
    "arrowhead/long700/predict":
        "e3387eb9f5cfe4ddd991d3de8a4891c18606152209473ba1ba0e058ea83650b3",
    "line/long700/hold":
        "07cdc598f9ba40353eb0503649d4b19ca932f6c0c2b56eea4cb365f525d800eb",
}
ZERO = {"seed": 5, **{f.key: f.default for f in PLANT_FIELDS}}  # every key of the table at 0


def digest(arrays: dict) -> str:
    h = hashlib.sha256()
    for k in KEYS:
        h.update(np.ascontiguousarray(arrays[k]).tobytes())
    return h.hexdigest()


@pytest.mark.parametrize("plant", ["absent", "zero"])
@pytest.mark.parametrize("name", ["arrowhead", "double_platoon", "line", "column"])
def test_zero_imperfection_is_bitwise_today(name, plant):
    for case, comm in CASES.items():
        sc = S.load(name).with_time(t_max=40.0)
        if comm:
            sc = sc.with_comm(**comm)
        if plant == "zero":
            sc = sc.with_plant(**ZERO)
            assert sc.robot_plant().ideal
        for shortcut in (True, False) if case == "predict" else (False,):
            res = inprocess.run(sc, shortcut=shortcut)
            key = f"{name}/{case}/{'central' if shortcut else 'agents'}"
            assert (res.ending.outcome, digest(res.arrays)) == ("t_max", GOLDEN[key]), key


def test_zero_imperfection_through_the_obstacles():
    for key, want in GOLDEN_LONG.items():
        name, _, model = key.split("/")
        sc = S.load(name).with_time(t_max=700.0).with_plant(**ZERO)
        if model == "hold":
            sc = sc.with_comm(peer_model="hold", delay=0.1)
        res = inprocess.run(sc)
        assert (res.ending.outcome, digest(res.arrays)) == ("t_max", want), key
