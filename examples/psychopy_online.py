"""A PsychoPy experiment that renders its face stimuli online with ``facestim serve``.

Start the server first (loopback only)::

    facestim serve --project my-project

(it answers at once and prepares the project's faces in the background; the script waits for
that before its first trial) then run this script with PsychoPy (``psychopy`` is not a facestim dependency; install it in
the experiment's own environment, with facestim importable for :mod:`pipeline.serve.client`,
or copy that one standard-library module next to the script). Each trial asks the server for
one face: an expression, a gaze toward the viewer or averted, a small camera orbit; the server
answers a PNG in about 0.2 s with a warm scene (256 x 256 preview, benchmarks/bench_serve.py),
so the next trial's image is requested during the inter-trial interval. Every trial's request,
the server's latency and the response are written to the CSV, so the run can be re-rendered
exactly (the same request and seed give the same pixels).
"""

from __future__ import annotations

import csv
import json
import random

from pipeline.serve.client import FaceStimClient

SERVER = "http://127.0.0.1:8765"
FACES = ["average_female", "average_male"]
EXPRESSIONS = ["neutral", "happiness", "surprise", "sadness"]
GAZES = {"direct": "camera", "averted_left": {"azimuth": 15}, "averted_right": {"azimuth": -15}}
TRIALS = 24
SIZE = 256
ITI_S = 0.8


def trial_list(seed: int = 1) -> list[dict]:
    rng = random.Random(seed)
    trials = []
    for i in range(TRIALS):
        gaze = rng.choice(sorted(GAZES))
        trials.append({"trial": i, "face": rng.choice(FACES), "expression": rng.choice(EXPRESSIONS),
                       "gaze": gaze, "view_azimuth": rng.choice([-10, 0, 10]), "seed": i})
    return trials


def request_of(trial: dict) -> dict:
    return FaceStimClient.request(trial["face"], expression=trial["expression"], gaze=GAZES[trial["gaze"]],
                                  view={"azimuth": trial["view_azimuth"]}, size=SIZE, seed=trial["seed"])


def main() -> None:
    from psychopy import core, event, visual  # only here: this module compiles without PsychoPy

    client = FaceStimClient(SERVER)
    print("faces on the server:", client.faces())
    client.wait_warm()   # every face's scene prepared: no trial waits for one
    win = visual.Window(size=(800, 600), color=(0.5, 0.5, 0.5), units="pix", fullscr=False)
    stim = visual.ImageStim(win, size=(SIZE * 2, SIZE * 2))
    prompt = visual.TextStim(win, text="Is the face looking at you?  y / n", pos=(0, -300), height=20)
    clock = core.Clock()
    trials = trial_list()
    with open("online_faces.csv", "w", newline="", encoding="utf-8") as handle:
        writer = csv.DictWriter(handle, fieldnames=[*trials[0], "request", "latency_ms", "round_trip_ms",
                                                    "response", "rt_s"])
        writer.writeheader()
        image = client.render(**request_of(trials[0]), output="image")
        for i, trial in enumerate(trials):
            latency, round_trip = client.last_latency_ms, client.last_round_trip_ms
            stim.image = image
            stim.draw()
            prompt.draw()
            win.flip()
            clock.reset()
            keys = event.waitKeys(keyList=["y", "n", "escape"], timeStamped=clock)
            win.flip()
            if keys[0][0] == "escape":
                break
            iti = core.CountdownTimer(ITI_S)
            if i + 1 < len(trials):  # render the next face during the inter-trial interval
                image = client.render(**request_of(trials[i + 1]), output="image")
            writer.writerow({**trial, "request": json.dumps(request_of(trial)), "latency_ms": latency,
                             "round_trip_ms": round_trip, "response": keys[0][0], "rt_s": keys[0][1]})
            while iti.getTime() > 0:
                core.wait(0.01)
    win.close()
    core.quit()


if __name__ == "__main__":
    main()
