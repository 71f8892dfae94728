"""Dynamic reverse correlation of a project (pipeline.render.revcorr, ``facestim revcorr ... --dynamic``):
AU time-curve clips on a generic rig through the stimulus stage and Mitsuba (32^2, 2 spp, 4 frames,
2 trials), the per-bin classification image, its heat map and clip, the CLI, and bad input as one
line with exit code 2."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

import pipeline.usd  # noqa: F401  (registers the schema plugin first)
from pipeline.cli import main
from pipeline.errors import InputError
from pipeline.model import revcorr as rc
from pipeline.render import revcorr as study
from pipeline.render.morph import read_video_info
from tests.stimulus_rigs import make_rigs

AUS = ["AU12", "AU01", "AU26"]


@pytest.fixture(scope="module")
def project(tmp_path_factory):
    root = tmp_path_factory.mktemp("revcorr_dynamic")
    make_rigs(root)
    return root


def tiny(project, n=2, seed=1, **kwargs):
    kwargs = {"aus": AUS, "fps": "3", "n_bins": 2, **kwargs}                 # 1 s at 3 fps: 4 frames
    return study.make_dynamic_study(project, "face_a", n, seed=seed, pairs=True, **kwargs)


def test_clips_render_the_curves_through_blend_shape_time_samples(project):
    from pxr import Usd, Vt

    from pipeline.render.colour import expose, srgb_encode

    s = tiny(project)
    assert s.n_frames == 4 and s.tokens.tolist() == AUS and s.meta["base"] == "face_a"
    report = study.write_dynamic_study(project, "clips", s, size=32, spp=2, outputs=("mp4", "png"))
    assert report.videos == 4 and report.frames == 16 and report.seconds_per_trial > 0
    videos = report.folder / "videos"
    assert sorted(p.name for p in videos.glob("*.mp4")) == ["trial0001_minus.mp4", "trial0001_plus.mp4",
                                                            "trial0002_minus.mp4", "trial0002_plus.mp4"]
    info = read_video_info(videos / "trial0002_minus.mp4")
    assert info == {"frames": 4, "fps": 3.0, "size": (32, 32)}
    frames = [np.asarray(Image.open(videos / "frames" / "trial0001_plus" / f"frame_{k:04d}.png")) for k in range(4)]
    assert frames[0].shape == (32, 32, 3)
    assert rc.read_stimulus_table(report.folder).noise.tobytes() == s.noise.tobytes()

    # frame k is the rig at the clip's weights of frame k: the same render as those weights set as defaults
    clips = study.ClipRenderer(project, s, report.folder, 32, 2)
    curves = s.curves(1, 0)
    again = clips.frames(curves)
    np.testing.assert_array_equal(again[3], frames[3])
    k = int(np.argmax(np.abs(curves - curves[0]).sum(1)))           # the frame furthest from the first
    assert k > 0 and not np.array_equal(again[k], again[0])          # the face moves
    session = clips.stage.GetSessionLayer()
    session.Clear()
    with Usd.EditContext(clips.stage, session):
        clips.stage.GetPrimAtPath(clips.animation).GetAttribute("blendShapeWeights").Set(
            Vt.FloatArray.FromNumpy(clips.weights(curves)[k].astype(np.float32)))
    clips.renderer.update(clips.stage, Usd.TimeCode.Default())
    still = np.round(srgb_encode(expose(clips.renderer.render()).image) * 255).astype(np.uint8)
    np.testing.assert_array_equal(still, again[k])

    # seeded and deterministic: the same study again gives the same tables and frames
    first = (report.folder / "curves.csv").read_bytes(), (videos / "frames" / "trial0002_minus" / "frame_0002.png"
                                                          ).read_bytes()
    study.write_dynamic_study(project, "clips", tiny(project), size=32, spp=2, outputs=("png",), force=True)
    assert (report.folder / "curves.csv").read_bytes() == first[0]
    assert (videos / "frames" / "trial0002_minus" / "frame_0002.png").read_bytes() == first[1]
    assert not list(videos.glob("*.mp4"))                            # --force replaced the old clips
    with pytest.raises(InputError, match="study 'clips' exists"):
        study.write_dynamic_study(project, "clips", s, size=32, render=False)


def test_dynamic_analysis_writes_the_ci_heat_map_and_clip(project):
    s = tiny(project, n=40, seed=5, kind="bins", sigma=0.3)
    study.write_dynamic_study(project, "analysed", s, render=False)
    template = np.zeros((2, 3))
    template[1, 0] = 1.0                                             # AU12 late
    answers = rc.simulate_observer(s, template.ravel(), 0.0, seed=0)
    responses = study.study_dir(project, "analysed") / "responses.csv"
    responses.write_text(rc.responses_csv(s, answers))
    report = study.analyse_dynamic(project, "analysed", responses, size=32, spp=2)
    assert sorted(p.name for p in report.files) == ["ci.csv", "ci.npy", "ci.npz", "ci_curves.csv",
                                                    "ci_expression.mp4", "ci_frames.png", "ci_heatmap.png"]
    per_bin = np.load(report.folder / "ci.npy")
    assert per_bin.shape == (2, 3) and np.unravel_index(np.abs(per_bin).argmax(), (2, 3)) == (1, 0)
    np.testing.assert_array_equal(per_bin, s.per_bin(rc.classification_image(s, answers, method="whitened").ci))
    lines = (report.folder / "ci.csv").read_text().splitlines()
    assert lines[0] == "label,token,bin,start_s,end_s,ci,z" and lines[4].startswith("AU12@bin1,AU12,1,")
    assert read_video_info(report.folder / "ci_expression.mp4")["frames"] == 4
    # the CI expression: base + k CI per bin, k putting the largest |CI| at weight 1
    curves = np.loadtxt(report.folder / "ci_curves.csv", delimiter=",", skiprows=1)[:, 2:]
    assert per_bin[1, 0] > 0 and report.scale == pytest.approx(1.0 / per_bin[1, 0])
    np.testing.assert_allclose(curves[2:, 0], 1.0)                   # bin 1 = frames 2, 3
    np.testing.assert_allclose(curves, np.clip(report.scale * per_bin[s.bins], 0, 1))
    heat = Image.open(report.folder / "ci_heatmap.png")
    assert heat.size[0] > 2 * study.HEAT_CELL and heat.size[1] >= study.MIN_BAR
    assert report.heat_limit == pytest.approx(np.abs(per_bin).max())
    again = study.analyse_dynamic(project, "analysed", responses, method="difference", video=False)
    assert not (again.folder / "ci_expression.mp4").exists() and not (again.folder / "ci_frames.png").exists()
    np.testing.assert_array_equal(np.load(again.folder / "ci.npy"), s.per_bin(rc.classification_image(s, answers).ci))


def run(capsys, *argv):
    code = main(["-q", "revcorr", *argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_cli_dynamic_stimuli_simulate_analyse(project, capsys, tmp_path):
    p = str(project)
    code, out, err = run(capsys, "stimuli", "--project", p, "--dynamic", "--base", "face_a", "--aus", "AU12,AU01",
                         "--trials", "2", "--pairs", "--out", "cli_dyn", "--size", "32", "--fps", "3", "--bins", "2",
                         "--spp", "2", "--video", "both", "--seed", "4")
    assert code == 0, err
    assert ("2 trials (pairs) of pulses AU curves, 2 AUs x 2 time bins, 4 frames at 3 fps, seed 4; 4 clips (scene "
            "build") in out
    folder = study.study_dir(project, "cli_dyn")
    assert (folder / "videos" / "trial0002_plus.mp4").is_file()
    assert len(list((folder / "videos" / "frames" / "trial0002_plus").glob("*.png"))) == 4

    code, out, err = run(capsys, "stimuli", "--project", p, "--dynamic", "--base", "face_a", "--aus", "AU12,AU01",
                         "--trials", "600", "--pairs", "--out", "cli_sim", "--bins", "4", "--fps", "12",
                         "--no-render")
    assert code == 0, err
    assert "0 clips" in out
    responses = tmp_path / "answers.csv"
    code, out, err = run(capsys, "simulate", "--project", p, "--stimuli", "cli_sim", "--template",
                         "AU12@bin2-3=1,AU01@bin0=-0.5", "--internal-noise", "0.5", "--out", str(responses))
    assert code == 0, err
    assert "600 simulated answers (internal noise 0.5); r(CI, template) by trials (whitened): 100: " in out
    assert float(out.split("600: ")[1].split()[0]) > 0.8
    assert responses.read_text().splitlines()[1].startswith("1,trial0001_")
    code, out, err = run(capsys, "analyse", "--project", p, "--stimuli", "cli_sim", "--responses", str(responses),
                         "--no-video", "--dynamic")
    assert code == 0, err
    assert "classification image of 600 trials (whitened) over AU x time bin; strongest: AU12@bin" in out
    assert (folder.parent / "cli_sim" / "analysis" / "ci_heatmap.png").is_file()


@pytest.mark.parametrize("argv, message", [
    (["--bins", "0"], "0 time bins for 4 frames (need 1 <= bins <= frames)"),
    (["--bins", "5"], "5 time bins for 4 frames (need 1 <= bins <= frames)"),
    (["--aus", "AU12,AU43"], "AU43 is not among the rig's 66 blend shapes"),
    (["--aus", "AU99"], "unknown FACS action unit 99 in 'AU99'"),
    (["--sigma", "0.2"], "--sigma applies to --curves bins (pulses take --max-aus and --min-peak)"),
    (["--max-aus", "4"], "active AUs per image must be an integer 1-3 (the study's AUs), got 4"),
    (["--size", "33"], "--size must be an even number of pixels >= 16 (H.264 needs even sizes), got 33"),
    (["--space", "shape"], "--dynamic studies put noise on AU time curves (--space au or none), not shape"),
    (["--fps", "fast"], "frame rate 'fast' is not a number or a ratio such as 30000/1001"),
])
def test_bad_dynamic_stimuli_are_one_line(project, capsys, argv, message):
    code, out, err = run(capsys, "stimuli", "--project", str(project), "--dynamic", "--base", "face_a", "--aus",
                         "AU12,AU01,AU26", "--trials", "2", "--out", "bad", "--fps", "3", "--size", "32", *argv)
    assert code == 2 and message in err and err.count("\n") == 1
    assert not study.study_dir(project, "bad").exists()              # nothing half-written


def test_bad_dynamic_responses_and_options_are_one_line(project, capsys, tmp_path):
    p = str(project)
    s = tiny(project, n=3, seed=2)
    study.write_dynamic_study(project, "answers", s, render=False)
    responses = tmp_path / "r.csv"
    for text, message in [
        ("trial,chosen\n1,plus\n4,minus\n", "r.csv: line 3: trial 4 is not in the stimuli (trials 1-3)"),
        ("trial,chosen\n1,trial0002_plus.mp4\n",
         "r.csv: line 2: trial 1: chosen 'trial0002_plus.mp4' is neither of its images (trial0001_plus.mp4 / "
         "trial0001_minus.mp4) nor plus/minus"),
        ("trial,chosen\n1,plus\n3,minus\n", "r.csv: trial 2 of the stimuli has no response (2 of 3 trials answered)"),
    ]:
        responses.write_text(text)
        code, _, err = run(capsys, "analyse", "--project", p, "--stimuli", "answers", "--responses", str(responses))
        assert code == 2 and message in err and err.count("\n") == 1
    assert not (study.study_dir(project, "answers") / "analysis").exists()
    code, _, err = run(capsys, "simulate", "--project", p, "--stimuli", "answers", "--template", "AU45@bin0=1",
                       "--out", str(responses))
    assert code == 2 and "--template: 'AU45@bin0=1' is not TOKEN[@binK or @binA-B]=WEIGHT with an AU of the " \
                         "study (AU12, AU01, AU26)" in err
    code, _, err = run(capsys, "simulate", "--project", p, "--stimuli", "answers", "--template", "AU12@bin2=1",
                       "--out", str(responses))
    assert code == 2 and "--template: 'AU12@bin2=1': the study has bins 0-1" in err
    code, _, err = run(capsys, "stimuli", "--project", p, "--space", "au", "--base", "face_a", "--trials", "2",
                       "--out", "static", "--bins", "3")
    assert code == 2 and "--bins applies to dynamic studies (give --dynamic)" in err
    code, _, err = run(capsys, "stimuli", "--project", p, "--base", "face_a", "--trials", "2", "--out", "static")
    assert code == 2 and "--space is required (shape, texture, au), or --dynamic for AU time curves" in err
    study.write_study(project, "static_au", study.make_study(project, "au", "face_a", 4, aus=["AU12"]), render=False)
    responses.write_text("trial,response\n1,1\n2,0\n3,1\n4,0\n")
    code, _, err = run(capsys, "analyse", "--project", p, "--stimuli", "static_au", "--responses", str(responses),
                       "--dynamic")
    assert code == 2 and "study 'static_au' is a static study (leave out --dynamic)" in err
    code, _, err = run(capsys, "analyze", "--project", p, "--stimuli", "static_au", "--responses", str(responses),
                       "--no-video")
    assert code == 2 and "--spp and --no-video apply to dynamic studies ('static_au' is static)" in err
