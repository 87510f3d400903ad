"""TalkingHead: training, animation from speech, exact save/load round trips, refused model files, bad input."""

from __future__ import annotations

import io
import json
import pickle

import pytest
import torch
from _trained import corpora, refit, trained

from facetorch.animation.region import LeafRegion
from facetorch.appearance.hierarchy import LOWPASS_SIGMA, Node
from facetorch.errors import InputError, ModelFileError
from facetorch.io.corpus import SAMPLE_RATE
from facetorch.io.model_file import FORMAT_VERSION, digest
from facetorch.model import SPEECH_KIND, TalkingHead
from facetorch.speech.dual_hmm import covariance_form
from facetorch.speech.speech_model import MOUTH_MAP, mouth_map_dims
from facetorch.synthetic import make_corpus


@pytest.fixture(scope="module")
def head() -> TalkingHead:
    return trained()


@pytest.fixture(scope="module")
def saved(head: TalkingHead, tmp_path_factory: pytest.TempPathFactory):
    return head.save(tmp_path_factory.mktemp("model") / "speaker.pt")


@pytest.fixture(scope="module")
def paper_head() -> TalkingHead:
    """The model with the paper's speech parameters (MFCC PCA, no mouth map): what files before version 9 hold."""
    return trained("mfcc")


@pytest.fixture(scope="module")
def paper_saved(paper_head: TalkingHead, tmp_path_factory: pytest.TempPathFactory):
    return paper_head.save(tmp_path_factory.mktemp("model") / "paper.pt")


def test_training_pairs_every_50hz_frame(head: TalkingHead) -> None:
    n = head.dual.train_app.shape[0]
    train, _ = corpora()
    # every frame is usable, so one run covering the 50 Hz frames of the whole clip
    assert head.run_lengths.tolist() == [n]
    # speech frames j with j / 50 ≤ (T − 1) / 25, less the last `lag` mouths (their speech is past the end)
    assert n == round(train.duration * 50) - 1 - head.lag
    assert head.train_c.shape == (n, head.mouth.appearance.n_components)
    # λA observes all of the c of a low-passed mouth model of its own, of the same frames
    assert head.observed.texture_sigma == LOWPASS_SIGMA and head.mouth.texture_sigma == 0
    seen25 = head.observed.encode(train.frames, train.landmarks.float())[0]
    assert head.dual.train_app.shape == (n, head.observed.appearance.n_components)
    torch.testing.assert_close(head.dual.train_app[::2], seen25[: head.train_c[::2].shape[0]], rtol=1e-4, atol=1e-4)
    assert head.train_hue.shape == (n, head.mouth.colour.hue.n_components)
    # the 50 Hz c are the 25 fps c interpolated: even frames are the video frames themselves
    c25 = head.mouth.encode(train.frames, train.landmarks.float())[0]
    torch.testing.assert_close(head.train_c[::2], c25[: head.train_c[::2].shape[0]], rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(
        head.train_c[1::2], (c25[:-1] + c25[1:])[: head.train_c[1::2].shape[0]] / 2, rtol=1e-4, atol=1e-4
    )


@pytest.mark.parametrize("seconds", [1.0, 0.05, 0.061, 1.3])
def test_animation_has_one_frame_per_video_frame(head: TalkingHead, seconds: float) -> None:
    wave = corpora()[1].audio[: round(seconds * SAMPLE_RATE)]
    anim = head.animate(wave)
    t = round(wave.numel() / SAMPLE_RATE * head.fps)
    assert anim.mouth_c.shape == (t, head.train_c.shape[1])
    assert anim.mouth_shape.shape == (t, 20, 2)
    assert anim.mouth_hue.shape == (t, head.train_hue.shape[1]) and anim.mouth_sat.shape == (t, head.train_sat.shape[1])
    assert bool(torch.isfinite(anim.mouth_shape).all())


def test_chosen_mouths_are_training_mouths_and_smoothing_is_optional(head: TalkingHead) -> None:
    wave = corpora()[1].audio[: 2 * SAMPLE_RATE]
    for method in ("paper", "dp"):
        anim = head.animate(wave, trellis=method, window=1)
        index = anim.trellis.index[0]
        torch.testing.assert_close(anim.mouth_c50, head.train_c[index])  # no smoothing: the training mouths themselves
        # every chosen frame belongs to its decoded state's column
        assert torch.equal(head.dual.alloc[index], anim.decoded.states[0])
        smoothed = head.animate(wave, trellis=method, window=5)
        assert smoothed.mouth_c50.shape == anim.mouth_c50.shape
        assert float(smoothed.mouth_c50.diff(dim=0).abs().mean()) < float(anim.mouth_c50.diff(dim=0).abs().mean())


def test_dp_weight_zero_is_the_per_column_speech_nearest(head: TalkingHead) -> None:
    wave = corpora()[1].audio[:SAMPLE_RATE]
    anim = head.animate(wave, trellis="dp", weight=0.0, window=1)
    speech = head.aligned(head.speech_parameters(wave))[0]
    states = anim.decoded.states[0]
    icov = torch.linalg.inv(head.dual.speech_covars)
    for t in range(0, speech.shape[0], 7):
        cells = (head.dual.alloc == states[t]).nonzero()[:, 0]
        diff = head.dual.train_speech[cells] - speech[t]
        d = ((diff @ icov[states[t]]) * diff).sum(1)
        assert int(anim.trellis.index[0, t]) == int(cells[d.argmin()])


def test_audio_visual_lag_is_estimated_and_applied(head: TalkingHead, paper_head: TalkingHead) -> None:
    lead_ms = corpora()[0].meta["synthetic"]["lead_ms"]  # the synthetic mouth leads its sound by this
    assert 1 <= head.lag <= 5 and abs(head.lag * 20 - lead_ms) <= 40, (head.lag, lead_ms)
    assert paper_head.lag == head.lag  # estimated on the PCA's b_S, before the mouth map
    # training pairs: the mouth at t with the speech at t + lag (the corpus is one run)
    train = corpora()[0]
    assert head.run_lengths.numel() == 1
    for model in (paper_head, head):
        b = model.speech_parameters(train.audio)[0]
        n = model.dual.train_speech.shape[0]
        # the map stacks ±context frames within the run: its last `context` frames repeat the run's end
        inner = n - model.speech.context
        torch.testing.assert_close(model.dual.train_speech[:inner], b[model.lag : model.lag + inner])
    # animation: frame t is driven by b_S(t + lag), the end repeating the last frame
    x = torch.arange(5.0).reshape(1, 5, 1)
    expected = torch.tensor([min(t + head.lag, 4) for t in range(5)], dtype=torch.float32)
    assert torch.equal(head.aligned(x)[0, :, 0], expected)
    # a lag chosen by hand is used as given
    fixed = refit(head, states=3, lag=0, n_iter=3)
    assert fixed.lag == 0 and fixed.dual.train_app.shape[0] == head.dual.train_app.shape[0]


def test_lambda_s_is_diagonal_when_its_states_hold_few_frames(head) -> None:
    n_pairs = head.dual.train_speech.shape[0]
    assert covariance_form(n_pairs, head.n_states) == "diag"  # 5 s of speech: tens of frames a state
    covars = head.dual.speech.covars
    assert torch.equal(covars, torch.diag_embed(covars.diagonal(dim1=1, dim2=2)))
    # on the same pairs, the diagonal form keeps the full form's variances and drops the rest
    full, diag = (refit(head, states=3, n_iter=3, speech_covariance=form).dual for form in ("full", "diag"))
    assert torch.equal(full.alloc, diag.alloc)
    off_diagonal = full.speech.covars - torch.diag_embed(full.speech.covars.diagonal(dim1=1, dim2=2))
    assert float(off_diagonal.abs().max()) > 0
    torch.testing.assert_close(diag.speech.covars, full.speech.covars - off_diagonal, rtol=1e-4, atol=1e-6)


def test_default_speech_parameters_are_the_mouth_map_of_log_mel_energies(head, paper_head) -> None:
    assert head.speech.kind == SPEECH_KIND == "fbank" and head.speech.mapped
    assert head.speech.mouth_map == MOUTH_MAP == "conv" and head.speech.context == head.speech.net.radius
    n_pairs, k = head.dual.train_speech.shape[0], head.train_c.shape[1]
    assert head.dual.train_speech.shape[1] == min(k, mouth_map_dims(n_pairs, head.n_states))
    assert paper_head.speech.kind == "mfcc" and not paper_head.speech.mapped
    assert paper_head.dual.train_speech.shape[1] == paper_head.speech.pca.n_components  # the paper's b_S
    # the map's b_S are coordinates of predicted mouths: a linear read of them explains more of the
    # training mouths than one of the paper's b_S does

    def explained(model: TalkingHead) -> float:
        c = model.train_c - model.train_c.mean(0)
        residual = model.dual.train_speech @ torch.linalg.lstsq(model.dual.train_speech, c).solution - c
        return float(1 - residual.square().sum() / c.square().sum())

    assert explained(head) > explained(paper_head)


def test_audio_read_in_pieces_animates_as_the_whole(head: TalkingHead) -> None:
    wave = corpora()[1].audio[: round(2.3 * SAMPLE_RATE)]
    whole = head.animate(wave)
    pieces = head.animate(iter(wave.split(9_999)))  # pieces as a file streams them, never cut on a frame
    # integer trellis picks; the mouth_c they pick are compared within float32 rounding below
    assert torch.equal(pieces.trellis.index, whole.trellis.index)
    torch.testing.assert_close(pieces.mouth_c, whole.mouth_c)
    torch.testing.assert_close(head.speech_parameters(wave.split(777)), head.speech_parameters(wave))
    with pytest.raises(InputError, match="shorter than one video frame"):
        head.animate(iter([wave[:700], wave[:500]]))


def test_speech_decodes_the_allocated_states_of_most_training_frames(record_property) -> None:
    """Issue 4's figure, at ``scripts/dual_hmm_agreement.py``'s setting (60 s at 64 px, 16 states):
    λS's Viterbi states of the training speech are the λA allocation of about half the frames (0.510
    here, 0.505 on held-out speech), more than with the paper's λA of the sharp mouth (0.425), whose
    aliased components speech cannot know. The bounds leave room for another machine's rounding of
    the HMM fits and another seed's corpus (0.45, and above the sharp mouth's; 0.5 had sat on the
    measured value); ``scripts/seed_margins.py`` measures both over seeds."""
    train = make_corpus(seconds=60.0, size=64, speaker=0, seed=1)

    def agreement(head: TalkingHead) -> float:
        runs = head.dual.train_speech.split(head.run_lengths.tolist())
        decoded = torch.cat([head.dual.viterbi(r[None]).states[0] for r in runs])
        return float((decoded == head.dual.alloc).double().mean())

    low_passed, sharp = (agreement(TalkingHead.fit(train, seed=0, hmm_sigma=sigma)) for sigma in (LOWPASS_SIGMA, 0.0))
    record_property("agreement", low_passed)
    record_property("agreement_sharp_mouth", sharp)
    assert low_passed > 0.45 and low_passed > sharp, (low_passed, sharp)


def test_silence_and_tiny_audio(head: TalkingHead) -> None:
    anim = head.animate(torch.zeros(SAMPLE_RATE))
    assert anim.mouth_c.shape[0] == 25 and bool(torch.isfinite(anim.mouth_c).all())
    one_frame = SAMPLE_RATE // 25
    assert head.animate(corpora()[1].audio[:one_frame]).mouth_c.shape[0] == 1
    with pytest.raises(InputError, match="shorter than one video frame"):
        head.animate(corpora()[1].audio[: one_frame - 1])
    with pytest.raises(InputError):
        head.animate(torch.zeros(0))


def test_bad_animation_input(head: TalkingHead) -> None:
    wave = corpora()[1].audio[:SAMPLE_RATE].clone()
    with pytest.raises(InputError, match="trellis method"):
        head.animate(wave, trellis="beam")
    with pytest.raises(InputError, match="window"):
        head.animate(wave, window=4)
    with pytest.raises(InputError, match="weight"):
        head.animate(wave, weight=-1.0)
    with pytest.raises(InputError):
        head.animate(wave[None])  # (1, N): one waveform is (N,)
    wave[100] = float("nan")
    with pytest.raises(InputError):
        head.animate(wave)


def test_save_load_round_trips_exactly(head: TalkingHead, saved) -> None:
    again = TalkingHead.load(saved)
    a, b = head.state_dict(), again.state_dict()
    assert a.keys() == b.keys()
    for key in a:
        # bitwise is the contract: a round trip restores the buffers exactly (the same ops, the same bits)
        assert a[key].dtype == b[key].dtype and torch.equal(a[key], b[key]), key
    assert again.config == head.config
    wave = corpora()[1].audio
    for method in ("paper", "dp"):
        x, y = head.animate(wave, trellis=method), again.animate(wave, trellis=method)
        assert torch.equal(x.trellis.index, y.trellis.index)
        assert torch.equal(x.mouth_shape, y.mouth_shape)


def _payload(path) -> dict:
    return torch.load(path, weights_only=True)


def test_version_1_files_load_as_lambda_s_of_b_s_alone(paper_head: TalkingHead, paper_saved, tmp_path) -> None:
    # a version-1 file: its λS observes b_S alone (no deltas); here the current model with a
    # λS that observes its b_S and Δb_S, cut back to the b_S block and written as version 1
    payload = _payload(paper_saved)
    with_delta = refit(
        paper_head,
        states=3,
        n_iter=3,
        speech_deltas=1,
        observed=paper_head.observed,
        observed_runs=[paper_head.dual.train_app],
    )
    assert with_delta.dual.speech_deltas == 1
    state = {k: v for k, v in payload["state"].items()}
    ds = paper_head.dual.train_speech.shape[1]
    state["dual.speech.means"] = with_delta.dual.speech.means[:, :ds].contiguous()
    state["dual.speech.covars"] = with_delta.dual.speech_covars.contiguous()
    for name in ("log_pi", "log_T"):
        state[f"dual.speech.{name}"] = with_delta.dual.speech.state_dict()[name]
    for name in ("log_pi", "log_T", "means", "covars"):
        state[f"dual.appearance.{name}"] = with_delta.dual.appearance.state_dict()[name]
    for name in ("alloc", "fallback", "spread"):
        state[f"dual.{name}"] = getattr(with_delta.dual, name)
    old = tmp_path / "version-1.pt"
    torch.save({**payload, "format_version": 1, "state": state, "sha256": digest(payload["config"], state)}, old)
    loaded = TalkingHead.load(old)
    assert loaded.dual.speech_deltas == 0
    b = paper_head.aligned(paper_head.speech_parameters(corpora()[1].audio[:SAMPLE_RATE]))
    path, _ = loaded.dual.speech.viterbi(b)
    # integer states of the same Viterbi on the same inputs
    assert torch.equal(loaded.dual.viterbi(b).viterbi, path)  # Viterbi of b_S alone
    assert loaded.animate(corpora()[1].audio[:SAMPLE_RATE]).mouth_c.shape[0] == 25
    # files before version 4 also held the MFCC constants, which loading ignores
    stored = {**state, "speech.mfcc.transform.dct_mat": torch.zeros(26, 13)}
    legacy = tmp_path / "version-3.pt"
    torch.save({**payload, "format_version": 3, "state": stored, "sha256": digest(payload["config"], stored)}, legacy)
    assert torch.equal(TalkingHead.load(legacy).speech.analysis.dct, paper_head.speech.analysis.dct)


def test_version_2_files_load_with_lambda_a_of_the_rendered_mouth(head: TalkingHead, saved, tmp_path) -> None:
    # a version-2 file: no observed mouth of its own, λA of the hierarchy's mouth c (hmm_sigma=0)
    paper = refit(head, states=3, n_iter=3)
    assert paper.observed is None and paper.observed_mouth is paper.mouth
    # bitwise: λA observes the very tensor train_c (no recomputation)
    assert torch.equal(paper.dual.train_app, head.train_c)
    config = json.loads(json.dumps(paper.config))
    del config["observed"]
    config["format_version"] = 2
    state, text = paper.state_dict(), json.dumps(config)
    old = tmp_path / "version-2.pt"
    torch.save(
        {
            "format": "facetorch.TalkingHead",
            "format_version": 2,
            "config": text,
            "state": state,
            "sha256": digest(text, state),
        },
        old,
    )
    loaded = TalkingHead.load(old)
    assert loaded.observed is None
    wave = corpora()[1].audio[:SAMPLE_RATE]
    # bitwise is the contract: a round trip restores the buffers exactly (the same ops, the same bits)
    assert torch.equal(loaded.animate(wave).trellis.index, paper.animate(wave).trellis.index)


def test_version_3_files_load_as_mfcc_models(paper_head: TalkingHead, tmp_path) -> None:
    # a version-3 file: its speech model names no features (they were always MFCCs)
    config = json.loads(json.dumps(paper_head.config))
    for name in ("kind", "n_mels", "context", "mouth_map"):  # (n_mels and context since version 9, mouth_map 10)
        del config["speech"][name]
    config["format_version"] = 3
    state = {k: v for k, v in paper_head.state_dict().items() if not k.startswith("speech.map_")}
    text = json.dumps(config)
    old = tmp_path / "version-3.pt"
    payload = {"format": "facetorch.TalkingHead", "format_version": 3, "config": text, "state": state}
    torch.save({**payload, "sha256": digest(text, state)}, old)
    loaded = TalkingHead.load(old)
    assert loaded.speech.kind == "mfcc"
    wave = corpora()[1].audio[:SAMPLE_RATE]
    assert torch.equal(loaded.animate(wave).trellis.index, paper_head.animate(wave).trellis.index)


def test_version_10_files_load_with_the_estimated_parent_noise(head: TalkingHead, saved, tmp_path) -> None:
    # a version-10 file: no measured variance of the mouth that the face leaves unexplained
    key = "hierarchy.root.subnodes.mouth.unexplained"
    payload = _payload(saved)
    assert payload["state"][key].shape == (head.mouth.appearance.n_components,)
    state = {k: v for k, v in payload["state"].items() if not k.endswith(".unexplained")}  # every node's
    old = tmp_path / "version-10.pt"
    torch.save({**payload, "format_version": 10, "state": state, "sha256": digest(payload["config"], state)}, old)
    loaded = TalkingHead.load(old)
    assert loaded.mouth.unexplained.numel() == 0
    measured = LeafRegion(head.hierarchy.root, head.mouth).noise["leaf"]
    estimated = LeafRegion(loaded.hierarchy.root, loaded.mouth).noise["leaf"]
    assert not torch.allclose(measured, estimated)
    head.mouth.unexplained = head.mouth.unexplained[:0]
    try:  # the estimate is what a model without the measurement uses
        torch.testing.assert_close(LeafRegion(head.hierarchy.root, head.mouth).noise["leaf"], estimated)
    finally:
        head.mouth.unexplained = payload["state"][key]


def test_plate_faces_are_stored_and_version_12_files_encode_them(
    head: TalkingHead, saved, tmp_path, monkeypatch
) -> None:
    payload = _payload(saved)
    keys = [f"plates.face_{part}" for part in ("c", "hue", "sat")]
    stored = [payload["state"][k] for k in keys]
    assert stored[0].shape == (len(head.plates), head.hierarchy.root.appearance.combined.n_components)
    state = {k: v for k, v in payload["state"].items() if k not in keys}
    old = tmp_path / "version-12.pt"
    torch.save({**payload, "format_version": 12, "state": state, "sha256": digest(payload["config"], state)}, old)
    legacy = TalkingHead.load(old)
    assert legacy.plates.face_c.numel() == 0
    encoded = legacy.plates.faces(legacy.hierarchy.root)  # encoded from the decoded plates, as before version 13
    for a, b in zip(encoded, stored, strict=True):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)
    loaded = TalkingHead.load(saved)

    def refuse(*args, **kwargs):
        raise AssertionError("the stored plate faces were encoded again")

    monkeypatch.setattr(Node, "encode", refuse)
    for a, b in zip(loaded.plates.faces(loaded.hierarchy.root), stored, strict=True):
        assert torch.equal(a, b)


def test_the_same_model_is_the_same_bytes_under_any_name(head: TalkingHead, tmp_path) -> None:
    # bitwise is the contract: the file holds the model alone, not the (temporary) name it was written under
    assert head.save(tmp_path / "a.pt").read_bytes() == head.save(tmp_path / "another-name.pt").read_bytes()


def test_refused_model_files(saved, tmp_path) -> None:
    data = saved.read_bytes()
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(data[: len(data) // 2])
    tampered = tmp_path / "tampered.pt"
    flipped = bytearray(data)
    for i in range(len(flipped) // 3, len(flipped) // 3 + 64):
        flipped[i] ^= 0xFF
    tampered.write_bytes(bytes(flipped))
    other = tmp_path / "other-version.pt"
    payload = _payload(saved)
    payload["format_version"] = FORMAT_VERSION + 1
    torch.save(payload, other)
    pickled = tmp_path / "pickled.pt"
    payload = _payload(saved)
    payload["config"] = io.BytesIO(b"an object, not plain data")
    torch.save(payload, pickled)
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(3)}, foreign)
    inconsistent = tmp_path / "inconsistent.pt"
    payload = _payload(saved)
    payload["config"] = json.dumps({**json.loads(payload["config"]), "hierarchy": {}})
    payload["sha256"] = digest(payload["config"], payload["state"])  # consistent checksum, inconsistent model
    torch.save(payload, inconsistent)
    edited = tmp_path / "edited.pt"
    payload = _payload(saved)
    payload["state"]["train_c"][0, 0] += 1.0
    torch.save(payload, edited)
    forged = tmp_path / "forged.pt"  # a consistent checksum over a config no model has
    payload = _payload(saved)
    payload["config"] = json.dumps({**json.loads(payload["config"]), "fps": 0})
    payload["sha256"] = digest(payload["config"], payload["state"])
    torch.save(payload, forged)
    raw_pickle = tmp_path / "raw.pt"
    raw_pickle.write_bytes(pickle.dumps({"format": "facetorch.TalkingHead"}))
    text = tmp_path / "text.pt"
    text.write_text("hello\n")
    noise = tmp_path / "noise.pt"
    noise.write_bytes(bytes(range(256)) * 20)
    folder = tmp_path / "folder.pt"
    folder.mkdir()
    bad_text = tmp_path / "bad-utf8.pt"  # a flipped byte in a pickled string: the unpickler's UnicodeDecodeError
    at = data.index(b"facetorch.TalkingHead")
    bad_text.write_bytes(data[:at] + b"\x82" + data[at + 1 :])
    cases = {
        bad_text: "truncated or corrupt",
        truncated: "truncated",
        tampered: "corrupt",
        edited: "checksum does not match",
        other: f"version {FORMAT_VERSION + 1}",
        pickled: "pickled objects",
        foreign: "not a facetorch model file",
        inconsistent: "inconsistent",
        forged: "inconsistent model file .*fps must be a positive",
        raw_pickle: "no torch.save archive",
        text: "no torch.save archive",
        noise: "no torch.save archive",
        folder: "is a folder",
        tmp_path / "missing.pt": "no such model file",
    }
    for path, message in cases.items():
        with pytest.raises(ModelFileError, match=message) as err:
            TalkingHead.load(path)
        assert str(path) in str(err.value) and "\n" not in str(err.value) and "\x1b" not in str(err.value)
        assert "weights_only" not in str(err.value)  # never advise an unsafe load


def test_fit_options_are_checked() -> None:
    train, _ = corpora()
    with pytest.raises(InputError, match="app_components"):
        TalkingHead.fit(train, states=2, app_components=0)  # refused before any fitting


def test_float64_model_saves_loads_and_animates_as_in_memory(head: TalkingHead, tmp_path) -> None:
    double = TalkingHead.from_state(head.state_dict(), head.config).double()
    again = TalkingHead.load(double.save(tmp_path / "double.pt"))
    a, b = double.state_dict(), again.state_dict()
    # bitwise is the contract: a round trip restores the buffers exactly (the same ops, the same bits)
    assert all(a[key].dtype == b[key].dtype and torch.equal(a[key], b[key]) for key in a)
    wave = corpora()[1].audio[:SAMPLE_RATE].double()
    x, y = double.animate(wave), again.animate(wave)
    assert x.mouth_c.dtype == torch.float64
    assert torch.equal(x.trellis.index, y.trellis.index) and torch.equal(x.mouth_shape, y.mouth_shape)
