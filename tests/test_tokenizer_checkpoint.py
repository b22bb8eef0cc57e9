"""The instruction tokenizer of the pi0 path (issue 42): the full model's PaliGemma embedding needs a SentencePiece
tokenizer of its vocabulary (``--tokenizer-path``), and a checkpoint carries its own copy of the tokenizer, which
inference reads instead of the training machine's path."""

from __future__ import annotations

import io
import random
import shutil
import string

import pytest

import configs
from favla.data.tokenizer import ByteTokenizer, SentencePieceTokenizer
from favla.training.config import ConfigError


def _sentencepiece(path, vocab_size: int = 259):
    """A SentencePiece BPE model of ``vocab_size`` pieces trained here on random words (pad 0, as Gemma's)."""
    spm = pytest.importorskip("sentencepiece")
    rng = random.Random(0)
    words = [''.join(rng.choice(string.ascii_lowercase) for _ in range(rng.randint(3, 8))) for _ in range(400)]
    lines = [" ".join(rng.choice(words) for _ in range(10)) for _ in range(1000)]
    buf = io.BytesIO()
    spm.SentencePieceTrainer.train(sentence_iterator=iter(lines), model_writer=buf, vocab_size=vocab_size,
                                   model_type="bpe", pad_id=0, unk_id=1, bos_id=2, eos_id=3, minloglevel=2)
    path.write_bytes(buf.getvalue())
    return path


def test_the_paper_configs_need_a_sentencepiece_tokenizer_of_the_embeddings_vocabulary(tmp_path):
    """``<task>_paper`` (PaliGemma's 257152-row embedding) without ``--tokenizer-path`` used to tokenize with the
    259-id byte tokenizer silently; now each wrong tokenizer is one line naming the flag, before data or model."""
    import dataclasses

    from favla.training.data import check_tokenizer
    from favla.training.trainer import build_configs

    paper = configs.get_config("gear_paper")
    full = build_configs(paper)[0]
    assert full.vocab_size == 257152

    def refusal(**kw) -> str:
        with pytest.raises(ConfigError) as e:
            check_tokenizer(dataclasses.replace(paper, **kw), full)
        msg = str(e.value)
        assert "\n" not in msg and msg.startswith("tokenizer_path: ") and "--tokenizer-path" in msg
        return msg

    msg = refusal()
    assert ("--tokenizer-path is not set: the byte tokenizer's 259 ids would index favla_full's 257152-row "
            "(PaliGemma) embedding; pass the SentencePiece model of a 257152-token vocabulary with --tokenizer-path "
            "FILE") in msg and "--tokenizer-path byte to train it from scratch" in msg
    assert "pi0's embedding rows would be read by byte ids" in refusal(tokenizer_path="byte", init_from="/pi0")
    assert "pi0's embedding rows" not in refusal(init_from="/pi0")  # no byte escape offered with pi0 weights
    assert f"--tokenizer-path {tmp_path / 'nope.model'} does not exist" in refusal(
        tokenizer_path=str(tmp_path / "nope.model"))
    junk = tmp_path / "junk.model"
    junk.write_bytes(b"not a model")
    assert f"--tokenizer-path {junk} is not a SentencePiece model" in refusal(tokenizer_path=str(junk))
    sp = _sentencepiece(tmp_path / "sp259.model")
    assert (f"--tokenizer-path {sp} has 259 pieces, but favla_full's token embedding has 257152 rows"
            in refusal(tokenizer_path=str(sp)))
    # what is accepted: byte ids on purpose from scratch (favla.bench.train), and a tokenizer of the model's vocab
    assert isinstance(check_tokenizer(dataclasses.replace(paper, tokenizer_path="byte"), full), ByteTokenizer)
    demo = configs.get_config("demo")
    tiny = build_configs(demo)[0]
    assert isinstance(check_tokenizer(demo, tiny), ByteTokenizer)
    tok = check_tokenizer(dataclasses.replace(demo, tokenizer_path=str(sp)), tiny)
    assert isinstance(tok, SentencePieceTokenizer) and tok.vocab_size == tiny.vocab_size == 259


def test_the_cli_refuses_the_paper_config_without_a_tokenizer_before_the_data_and_the_model(tmp_path, capsys,
                                                                                              monkeypatch):
    from favla import train as train_cli
    from favla.training.trainer import Trainer

    monkeypatch.setattr(Trainer, "_init_params", lambda *a, **k: pytest.fail("the model was initialised"))
    rc = train_cli.main(["--config", "gear_paper", "--data-dir", str(tmp_path / "no_data"), "--checkpoint-dir",
                         str(tmp_path / "ck"), "--wandb-mode", "disabled"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.startswith("error: tokenizer_path: --tokenizer-path is not set") and "\n" not in err


def test_the_checkpoint_carries_its_tokenizer_and_inference_reads_that_copy(tiny_favla_checkpoint, tmp_path):
    """Training with ``--tokenizer-path`` copies the file into every step (covered by the checksums); inference
    tokenizes with that copy after the original is gone (it was the training machine's path), exports keep it,
    and a checkpoint that lacks it is refused in one line naming the file."""
    import numpy as np

    from favla.demo import train_checkpoint
    from favla.policy.loading import load_policy_parts
    from favla.training import checkpoint as ckpt

    (tmp_path / "train_machine").mkdir()
    sp = _sentencepiece(tmp_path / "train_machine" / "tok.model")
    want = SentencePieceTokenizer(sp).encode("mesh the gear onto the central pillar", 48)
    out = train_checkpoint("demo", data_dir=tiny_favla_checkpoint["data"], checkpoint_dir=tmp_path / "ck", steps=1,
                           batch_size=2, wandb_mode="disabled", progress_bar=False, log=lambda m: None,
                           tokenizer_path=str(sp))
    (step,) = ckpt.checkpoint_steps(out)
    copy = out / str(step) / ckpt.TOKENIZER_FILE
    assert copy.read_bytes() == sp.read_bytes()
    shutil.rmtree(sp.parent)  # inference runs on another machine: the training path is gone
    parts = load_policy_parts(out)
    assert parts.tokenizer_path == str(copy.absolute())
    policy = parts.make(_runtime(), instruction="mesh the gear onto the central pillar")
    tok = policy.builder.builder.tokenizer
    assert isinstance(tok, SentencePieceTokenizer) and tok.path == str(copy.absolute())
    for a, b in zip(tok.encode("mesh the gear onto the central pillar", 48), want):
        np.testing.assert_array_equal(a, b)
    exported = ckpt.export_for_inference(out, tmp_path / "exported")
    assert load_policy_parts(exported).tokenizer_path == str((exported / str(step) / ckpt.TOKENIZER_FILE).absolute())

    copy.write_bytes(copy.read_bytes()[:100])  # truncated: the step's checksums catch it
    with pytest.raises(ckpt.CheckpointError, match=r"tokenizer\.model: checksum mismatch"):
        load_policy_parts(out)
    copy.unlink()
    with pytest.raises(ckpt.CheckpointError) as e:
        load_policy_parts(out)
    assert str(e.value) == (f"{out.absolute() / str(step)}: trained with the SentencePiece tokenizer {sp} but holds "
                            f"no copy of it ({ckpt.TOKENIZER_FILE}); copy that file to {copy.absolute()}")


def _runtime():
    from favla.policy.config import RuntimeConfig

    return RuntimeConfig(mode="static", static_n=1)
