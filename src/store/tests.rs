use std::collections::BTreeMap;
use std::io::BufRead;
use std::path::Path;
use std::sync::Arc;

use serde_json::json;

use super::JobState::*;
use super::*;

fn open(dir: &Path) -> (Store, Recovery) {
    Store::open(dir, OpenOptions::default()).unwrap()
}

fn open_requeue(dir: &Path) -> (Store, Recovery) {
    Store::open(
        dir,
        OpenOptions {
            requeue_interrupted: true,
            resume_scans: false,
        },
    )
    .unwrap()
}

fn ids(jobs: &[JobRecord]) -> Vec<JobId> {
    jobs.iter().map(|j| j.id.clone()).collect()
}

fn all_events(store: &Store, id: &JobId) -> Vec<Event> {
    store.events_after(id, 0, u64::MAX).unwrap()
}

fn is_rfc3339_ms(s: &str) -> bool {
    let b = s.as_bytes();
    s.len() == 24
        && b[4] == b'-'
        && b[7] == b'-'
        && b[10] == b'T'
        && b[13] == b':'
        && b[16] == b':'
        && b[19] == b'.'
        && b[23] == b'Z'
        && s.bytes()
            .enumerate()
            .all(|(i, c)| [4, 7, 10, 13, 16, 19, 23].contains(&i) || c.is_ascii_digit())
}

/// A job brought to `state` through allowed transitions.
fn job_in(store: &Store, state: JobState) -> JobRecord {
    let job = store.create_job(None, &json!({})).unwrap();
    let path: &[JobState] = match state {
        Queued => &[],
        Running => &[Running],
        Solving => &[Running, Solving],
        Done => &[Running, Solving, Done],
        Failed => &[Running, Failed],
        Cancelled => &[Cancelled],
        Interrupted => &[Running, Interrupted],
        Paused => &[Running, Paused],
    };
    let mut rec = job;
    for s in path {
        rec = store.transition(&rec.id, *s, None).unwrap();
    }
    assert_eq!(rec.state, state);
    rec
}

#[test]
fn create_get_list_and_next_queued() {
    let dir = tempfile::tempdir().unwrap();
    let (store, rec) = open(dir.path());
    assert_eq!(rec, Recovery::default());
    assert_eq!(store.data_dir(), dir.path());
    assert_eq!(store.list_of(0, 10, None, None).unwrap(), (vec![], 0));
    assert_eq!(store.next_queued().unwrap(), None);

    let request = json!({"exposure_ms": 40, "pitches": [1, 2, 3], "nested": {"a": null}});
    let jobs: Vec<JobRecord> = (0..5)
        .map(|i| {
            store
                .create_job(Some(&format!("j{i}")), &json!({"i": i, "r": request}))
                .unwrap()
        })
        .collect();
    for (i, job) in jobs.iter().enumerate() {
        assert_eq!(job.state, Queued);
        assert_eq!(job.label.as_deref(), Some(format!("j{i}").as_str()));
        assert!(is_rfc3339_ms(&job.created_at), "{}", job.created_at);
        assert_eq!(
            (job.started_at.as_ref(), job.finished_at.as_ref()),
            (None, None)
        );
        assert_eq!(
            (job.attempts, job.retakes, job.error.as_ref()),
            (0, 0, None)
        );
        assert_eq!(store.get(&job.id).unwrap().as_ref(), Some(job));
    }
    let unlabelled = store.create_job(None, &json!(null)).unwrap();
    assert_eq!(store.get(&unlabelled.id).unwrap().unwrap().label, None);
    assert_eq!(store.get(&"nope".parse().unwrap()).unwrap(), None);
    let mut jobs = jobs;
    jobs.push(unlabelled);
    let rev: Vec<JobId> = ids(&jobs).into_iter().rev().collect();

    // Newest first, paged, with the total.
    let (page, total) = store.list_of(0, 2, None, None).unwrap();
    assert_eq!((ids(&page), total), (rev[0..2].to_vec(), 6));
    let (page, total) = store.list_of(2, 3, None, None).unwrap();
    assert_eq!((ids(&page), total), (rev[2..5].to_vec(), 6));
    let (page, total) = store.list_of(5, 100, None, None).unwrap();
    assert_eq!((ids(&page), total), (rev[5..].to_vec(), 6));
    assert_eq!(store.list_of(6, 100, None, None).unwrap(), (vec![], 6));
    assert_eq!(store.list_of(0, 0, None, None).unwrap(), (vec![], 6));
    assert_eq!(ids(&store.list_of(0, u64::MAX, None, None).unwrap().0), rev);
    assert_eq!(
        store.list_of(u64::MAX, u64::MAX, None, None).unwrap(),
        (vec![], 6)
    );
    assert_eq!(store.list_of(0, 10, None, None).unwrap().0[0], jobs[5]);

    // The state filter.
    store.transition(&jobs[1].id, Running, None).unwrap();
    store.transition(&jobs[3].id, Running, None).unwrap();
    store.transition(&jobs[0].id, Cancelled, None).unwrap();
    let (page, total) = store.list_of(0, 10, Some(Running), None).unwrap();
    assert_eq!(
        (ids(&page), total),
        (vec![jobs[3].id.clone(), jobs[1].id.clone()], 2)
    );
    let (page, total) = store.list_of(1, 1, Some(Queued), None).unwrap();
    assert_eq!((ids(&page), total), (vec![jobs[4].id.clone()], 3));
    assert_eq!(store.list_of(0, 10, Some(Done), None).unwrap(), (vec![], 0));

    // Oldest queued first.
    assert_eq!(store.next_queued().unwrap().unwrap().id, jobs[2].id);
    store.transition(&jobs[2].id, Running, None).unwrap();
    assert_eq!(store.next_queued().unwrap().unwrap().id, jobs[4].id);

    let counts = store.counts_by_state().unwrap();
    let mut expected: BTreeMap<JobState, u64> = JobState::ALL.iter().map(|s| (*s, 0)).collect();
    expected.insert(Queued, 2);
    expected.insert(Running, 3);
    expected.insert(Cancelled, 1);
    assert_eq!(counts, expected);
}

#[test]
fn exactly_the_allowed_transitions_work() {
    let allowed = [
        (Queued, Running),
        (Queued, Cancelled),
        (Queued, Paused),
        (Running, Solving),
        (Running, Done),
        (Running, Failed),
        (Running, Cancelled),
        (Running, Interrupted),
        (Running, Paused),
        (Paused, Queued),
        (Paused, Failed),
        (Paused, Cancelled),
        (Paused, Interrupted),
        (Solving, Done),
        (Solving, Failed),
        (Solving, Cancelled),
        (Solving, Interrupted),
        (Interrupted, Queued),
    ];
    let dir = tempfile::tempdir().unwrap();
    let (store, _) = open(dir.path());
    for from in JobState::ALL {
        for to in JobState::ALL {
            let job = job_in(&store, from);
            let events = all_events(&store, &job.id);
            let err = JobError::new("test", format!("{from} to {to}"));
            let result = store.transition(&job.id, to, Some(err.clone()));
            if allowed.contains(&(from, to)) {
                assert!(from.can_become(to));
                let rec = result.unwrap_or_else(|e| panic!("{from} → {to}: {e}"));
                assert_eq!(rec.state, to);
                assert_eq!(rec.error.as_ref(), Some(&err));
                assert_eq!(store.get(&job.id).unwrap().unwrap(), rec);
                let after = all_events(&store, &job.id);
                assert_eq!(after.len(), events.len() + 1);
                let last = after.last().unwrap();
                assert_eq!(last.kind, "state");
                assert_eq!(last.data["state"], json!(to.as_str()));
                assert_eq!(last.data["from"], json!(from.as_str()));
                assert_eq!(
                    last.data["error"],
                    json!({"code": "test", "message": err.message})
                );
            } else {
                assert!(!from.can_become(to));
                let e = result.unwrap_err();
                assert_eq!(e.code(), "job_invalid_transition", "{from} → {to}");
                assert!(
                    matches!(e, StoreError::InvalidTransition { from: f, to: t } if f == from && t == to)
                );
                assert!(e.to_string().contains(from.as_str()), "{e}");
                assert!(!e.help().is_empty());
                assert_eq!(store.get(&job.id).unwrap().unwrap(), job, "{from} → {to}");
                assert_eq!(all_events(&store, &job.id), events);
            }
        }
    }
    let e = store
        .transition(&"missing".parse().unwrap(), Running, None)
        .unwrap_err();
    assert_eq!(e.code(), "job_not_found");
}

#[test]
fn transitions_set_timestamps_attempts_and_error() {
    let dir = tempfile::tempdir().unwrap();
    let (store, _) = open(dir.path());
    let job = store.create_job(Some("x"), &json!({})).unwrap();
    let id = &job.id;
    store
        .set_progress(
            id,
            &Progress {
                frames_done: 3,
                frames_total: 54,
                ..Progress::default()
            },
        )
        .unwrap();

    let r1 = store.transition(id, Running, None).unwrap();
    assert_eq!(r1.attempts, 1);
    let started1 = r1.started_at.clone().unwrap();
    assert!(is_rfc3339_ms(&started1) && started1 >= job.created_at);
    assert_eq!(r1.finished_at, None);
    assert_eq!(
        r1.progress,
        Progress::default(),
        "a new attempt starts from zero"
    );

    let err = JobError::new("interrupted", "daemon stopped");
    let r = store
        .transition(id, Interrupted, Some(err.clone()))
        .unwrap();
    assert_eq!(
        (r.error.as_ref(), r.finished_at.as_ref()),
        (Some(&err), None)
    );
    let r = store.transition(id, Queued, None).unwrap();
    assert_eq!((r.error, r.attempts), (None, 1));

    std::thread::sleep(std::time::Duration::from_millis(5));
    let r2 = store.transition(id, Running, None).unwrap();
    assert_eq!(r2.attempts, 2);
    let started2 = r2.started_at.clone().unwrap();
    assert!(started2 > started1, "{started2} > {started1}");
    let r = store.transition(id, Solving, None).unwrap();
    assert_eq!((r.attempts, r.started_at.as_ref()), (2, Some(&started2)));
    assert_eq!(r.finished_at, None);
    let done = store.transition(id, Done, None).unwrap();
    let finished = done.finished_at.clone().unwrap();
    assert!(is_rfc3339_ms(&finished) && finished >= started2);
    assert_eq!(store.get(id).unwrap().unwrap(), done);

    // Failed and cancelled are terminal too.
    let f = job_in(&store, Running);
    let failure = JobError::new("camera_timeout", "no frame in 5 s");
    let f = store
        .transition(&f.id, Failed, Some(failure.clone()))
        .unwrap();
    assert!(f.finished_at.is_some());
    assert_eq!(store.get(&f.id).unwrap().unwrap().error, Some(failure));
    let c = job_in(&store, Queued);
    let c = store.transition(&c.id, Cancelled, None).unwrap();
    assert!(c.finished_at.is_some() && c.started_at.is_none() && c.attempts == 0);
}

#[test]
fn state_names_and_terminality() {
    for (s, name) in JobState::ALL.iter().zip(JobState::NAMES) {
        assert_eq!(s.as_str(), name);
        assert_eq!(s.to_string(), name);
        assert_eq!(name.parse::<JobState>().unwrap(), *s);
        assert_eq!(serde_json::to_value(s).unwrap(), json!(name));
        assert_eq!(serde_json::from_value::<JobState>(json!(name)).unwrap(), *s);
        assert_eq!(s.is_terminal(), matches!(s, Done | Failed | Cancelled));
    }
    let e = "Running".parse::<JobState>().unwrap_err();
    assert_eq!(e.code(), "job_bad_state");
    assert!(serde_json::from_value::<JobState>(json!("suspended")).is_err());
}

#[test]
fn job_id_validation() {
    for bad in [
        "",
        "..",
        ".",
        "a/b",
        "/",
        "A",
        "abcD",
        "%2e",
        "%2F",
        "a b",
        "a_b",
        "a\\b",
        "é",
        "a\0",
        &"a".repeat(65),
    ] {
        let e = bad.parse::<JobId>().unwrap_err();
        assert_eq!(e.code(), "job_bad_id", "{bad:?}");
        assert!(!e.help().is_empty());
        assert!(
            serde_json::from_value::<JobId>(json!(bad)).is_err(),
            "{bad:?}"
        );
    }
    for good in ["a", "0", "-", "c20260301-140509-3fa9c2", &"z".repeat(64)] {
        let id: JobId = good.parse().unwrap();
        assert_eq!((id.as_str(), id.to_string()), (good, good.to_string()));
        assert_eq!(serde_json::to_value(&id).unwrap(), json!(good));
        assert_eq!(serde_json::from_value::<JobId>(json!(good)).unwrap(), id);
    }
    let a = JobId::generate();
    let b = JobId::generate();
    for id in [&a, &b] {
        let s = id.as_str();
        assert_eq!(s.parse::<JobId>().unwrap(), *id);
        assert_eq!(s.len(), 23, "{s}");
        let b = s.as_bytes();
        assert!(b[0] == b'c' && b[9] == b'-' && b[16] == b'-', "{s}");
        assert!(s[1..9].bytes().all(|c| c.is_ascii_digit()), "{s}");
        assert!(s[10..16].bytes().all(|c| c.is_ascii_digit()), "{s}");
        assert!(s[17..].bytes().all(|c| c.is_ascii_hexdigit()), "{s}");
        assert!(&s[1..5] >= "2025", "{s}");
    }
    assert_ne!(a, b);
}

#[test]
fn events_are_global_monotone_and_filtered() {
    let dir = tempfile::tempdir().unwrap();
    let (store, _) = open(dir.path());
    let a = store.create_job(None, &json!({})).unwrap().id;
    let b = store.create_job(None, &json!({})).unwrap().id;
    let mut seen = Vec::new();
    for i in 0..6 {
        let job = if i % 2 == 0 { &a } else { &b };
        let e = store
            .append_event(job, "progress", &json!({"frames_done": i}))
            .unwrap();
        assert_eq!((&e.job, e.kind.as_str()), (job, "progress"));
        assert!(is_rfc3339_ms(&e.at));
        seen.push(e);
    }
    let all_a = all_events(&store, &a);
    let all_b = all_events(&store, &b);
    // Creation events, then the appended ones.
    assert_eq!(all_a.len(), 4);
    assert_eq!(all_b.len(), 4);
    assert_eq!(all_a[0].kind, "state");
    assert_eq!(all_a[0].data["state"], json!("queued"));
    assert!(all_a.iter().all(|e| e.job == a));
    assert!(all_b.iter().all(|e| e.job == b));
    let mut merged: Vec<u64> = all_a.iter().chain(&all_b).map(|e| e.seq).collect();
    merged.sort();
    merged.dedup();
    assert_eq!(merged.len(), 8, "seq is unique across jobs");
    assert!(seen.windows(2).all(|w| w[0].seq < w[1].seq));
    assert!(all_a.windows(2).all(|w| w[0].seq < w[1].seq));
    assert_eq!(
        &all_a[1..],
        &[seen[0].clone(), seen[2].clone(), seen[4].clone()]
    );

    let after = store.events_after(&a, seen[2].seq, 100).unwrap();
    assert_eq!(after, vec![seen[4].clone()]);
    let after = store.events_after(&a, seen[0].seq - 1, 100).unwrap();
    assert_eq!(after.len(), 3);
    let limited = store.events_after(&b, 0, 2).unwrap();
    assert_eq!(limited, all_b[..2].to_vec());
    assert_eq!(store.events_after(&b, 0, 0).unwrap(), vec![]);
    assert_eq!(store.events_after(&b, u64::MAX, 10).unwrap(), vec![]);

    // Retakes count and log; progress is stored without an event.
    assert_eq!(store.add_retake(&a, "saturated").unwrap(), 1);
    assert_eq!(store.add_retake(&a, "blurred").unwrap(), 2);
    let last = all_events(&store, &a).pop().unwrap();
    assert_eq!(
        (last.kind.as_str(), &last.data),
        ("retake", &json!({"reason": "blurred", "retakes": 2}))
    );
    assert!(last.seq > seen[5].seq);
    let n = all_events(&store, &a).len();
    let p = Progress {
        frames_done: 12,
        frames_total: 54,
        stage: Some("slices".into()),
        stage_done: 7,
        stage_total: 9,
    };
    store.set_progress(&a, &p).unwrap();
    let rec = store.get(&a).unwrap().unwrap();
    assert_eq!((rec.progress, rec.retakes), (p.clone(), 2));
    assert_eq!(all_events(&store, &a).len(), n);

    let missing: JobId = "missing".parse().unwrap();
    for e in [
        store.append_event(&missing, "x", &json!(1)).unwrap_err(),
        store.events_after(&missing, 0, 1).unwrap_err(),
        store.add_retake(&missing, "x").unwrap_err(),
        store.set_progress(&missing, &p).unwrap_err(),
        store.prepare_capture_dir(&missing).unwrap_err(),
    ] {
        assert_eq!(e.code(), "job_not_found", "{e}");
    }
}

#[test]
fn reopen_recovers_interrupted_jobs_and_moves_partials_aside() {
    let dir = tempfile::tempdir().unwrap();
    let (store, _) = open(dir.path());
    let running = job_in(&store, Running);
    let solving = job_in(&store, Solving);
    let queued = job_in(&store, Queued);
    let done = job_in(&store, Done);
    // An unfinished capture (frames, no manifest), a complete one whose solve
    // was cut short, and a done job's capture.
    for (job, manifest) in [(&running, false), (&solving, true), (&done, true)] {
        let d = store.prepare_capture_dir(&job.id).unwrap();
        assert!(!d.exists());
        std::fs::create_dir_all(&d).unwrap();
        std::fs::write(d.join("frame-000.png"), b"frame").unwrap();
        if manifest {
            std::fs::write(d.join("manifest.json"), b"{}").unwrap();
        }
    }
    let partial = |id: &JobId, n: u32| dir.path().join(format!("captures/.partial/{id}-{n}"));
    drop(store);

    let (store, rec) = open(dir.path());
    assert_eq!(
        rec.interrupted,
        vec![running.id.clone(), solving.id.clone()]
    );
    assert_eq!(rec.requeued, vec![]);
    for (job, was) in [(&running, "running"), (&solving, "solving")] {
        let now = store.get(&job.id).unwrap().unwrap();
        assert_eq!(now.state, Interrupted);
        assert_eq!(now.attempts, 1);
        let err = now.error.unwrap();
        assert_eq!(err.code, "interrupted");
        assert!(err.message.contains("daemon stopped"), "{}", err.message);
        assert!(err.message.contains(was), "{}", err.message);
        let last = all_events(&store, &job.id).pop().unwrap();
        assert_eq!(last.kind, "state");
        assert_eq!(last.data["state"], json!("interrupted"));
        assert_eq!(last.data["from"], json!(was));
        assert_eq!(last.data["error"]["code"], json!("interrupted"));
    }
    // The unfinished capture is moved aside; the complete one whose solve
    // was cut short stays, to be solved again from its frames.
    assert!(!store.capture_dir(&running.id).exists());
    assert!(partial(&running.id, 1).join("frame-000.png").exists());
    let last = all_events(&store, &running.id).pop().unwrap();
    assert_eq!(
        last.data["partial_dir"],
        json!(format!("captures/.partial/{}-1", running.id))
    );
    assert!(store.capture_is_complete(&solving.id));
    assert!(
        store
            .capture_dir(&solving.id)
            .join("frame-000.png")
            .exists()
    );
    let last = all_events(&store, &solving.id).pop().unwrap();
    assert_eq!(last.data["partial_dir"], json!(null));
    assert_eq!(store.partial_dirs().unwrap(), vec![partial(&running.id, 1)]);
    assert_eq!(store.get(&queued.id).unwrap().unwrap(), queued);
    assert_eq!(store.get(&done.id).unwrap().unwrap(), done);
    assert!(store.capture_dir(&done.id).join("manifest.json").exists());
    drop(store);

    // Nothing left to recover; requeueing is only for jobs found running now.
    let (store, rec) = open_requeue(dir.path());
    assert_eq!(rec, Recovery::default());
    assert_eq!(store.get(&running.id).unwrap().unwrap().state, Interrupted);
    assert_eq!(store.partial_dirs().unwrap().len(), 1);
}

#[test]
fn reopen_with_requeue_puts_interrupted_jobs_back() {
    let dir = tempfile::tempdir().unwrap();
    let (store, _) = open(dir.path());
    let job = job_in(&store, Running);
    let later = store.create_job(None, &json!({})).unwrap();
    std::fs::create_dir_all(store.capture_dir(&job.id)).unwrap();
    drop(store);

    let (store, rec) = open_requeue(dir.path());
    assert_eq!(rec.interrupted, vec![job.id.clone()]);
    assert_eq!(rec.requeued, vec![job.id.clone()]);
    let now = store.get(&job.id).unwrap().unwrap();
    assert_eq!((now.state, now.error, now.attempts), (Queued, None, 1));
    let states: Vec<_> = all_events(&store, &job.id)
        .iter()
        .map(|e| e.data["state"].as_str().unwrap().to_owned())
        .collect();
    assert_eq!(states, ["queued", "running", "interrupted", "queued"]);
    assert_eq!(
        store.partial_dirs().unwrap(),
        vec![dir.path().join(format!("captures/.partial/{}-1", job.id))]
    );
    // Queue order is creation order: the requeued job, older, runs first.
    assert_eq!(store.next_queued().unwrap().unwrap().id, job.id);
    assert_eq!(store.list_of(0, 10, Some(Queued), None).unwrap().1, 2);
    assert_eq!(store.get(&later.id).unwrap().unwrap(), later);
    let again = store.transition(&job.id, Running, None).unwrap();
    assert_eq!(again.attempts, 2);
}

#[test]
fn prepare_capture_dir_moves_earlier_attempts_aside() {
    let dir = tempfile::tempdir().unwrap();
    let (store, _) = open(dir.path());
    let id = store.create_job(None, &json!({})).unwrap().id;
    let cap = store.capture_dir(&id);
    assert_eq!(cap, dir.path().join("captures").join(id.as_str()));
    // First attempt, prepared before the running transition.
    assert_eq!(store.prepare_capture_dir(&id).unwrap(), cap);
    assert!(!cap.exists());
    store.transition(&id, Running, None).unwrap();
    std::fs::create_dir_all(&cap).unwrap();
    std::fs::write(cap.join("a1"), b"1").unwrap();
    store.transition(&id, Interrupted, None).unwrap();
    store.transition(&id, Queued, None).unwrap();

    // Second attempt, prepared before running: attempt 1's directory moves.
    assert_eq!(store.prepare_capture_dir(&id).unwrap(), cap);
    assert!(!cap.exists());
    let p1 = dir.path().join(format!("captures/.partial/{id}-1"));
    assert!(p1.join("a1").exists());
    store.transition(&id, Running, None).unwrap();
    std::fs::create_dir_all(&cap).unwrap();
    std::fs::write(cap.join("a2"), b"2").unwrap();

    // Prepared again while running attempt 2 (a daemon retrying in place): the
    // earlier attempt counts as 1, whose name is taken, so a suffix is added.
    assert_eq!(store.prepare_capture_dir(&id).unwrap(), cap);
    let p1b = dir.path().join(format!("captures/.partial/{id}-1-2"));
    assert!(p1b.join("a2").exists());
    assert!(p1.join("a1").exists(), "never overwritten");
    assert_eq!(store.partial_dirs().unwrap(), vec![p1, p1b]);
}

#[test]
fn a_second_store_on_the_same_dir_is_locked_out() {
    let dir = tempfile::tempdir().unwrap();
    let (first, _) = open(dir.path());
    first.create_job(None, &json!({})).unwrap();
    let e = Store::open(dir.path(), OpenOptions::default()).unwrap_err();
    assert_eq!(e.code(), "store_locked");
    let msg = e.to_string();
    assert!(msg.contains(&dir.path().display().to_string()), "{msg}");
    assert!(
        msg.contains(&format!("pid {}", std::process::id())),
        "{msg}"
    );
    assert!(e.help().contains("Only one daemon"));
    drop(first);
    let (second, _) = open(dir.path());
    assert_eq!(second.list_of(0, 10, None, None).unwrap().1, 1);
}

#[test]
fn a_newer_schema_is_refused_and_left_alone() {
    let dir = tempfile::tempdir().unwrap();
    drop(open(dir.path()));
    let db = dir.path().join("lamina.db");
    {
        let conn = rusqlite::Connection::open(&db).unwrap();
        conn.pragma_update(None, "user_version", 7).unwrap();
    }
    let e = Store::open(dir.path(), OpenOptions::default()).unwrap_err();
    assert_eq!(e.code(), "store_too_new");
    let msg = e.to_string();
    assert!(
        msg.contains("lamina.db") && msg.contains("version 7"),
        "{msg}"
    );
    assert!(
        msg.contains(&format!("supports up to {}", super::index::SCHEMA_VERSION)),
        "{msg}"
    );
    let conn = rusqlite::Connection::open(&db).unwrap();
    let v: i64 = conn
        .pragma_query_value(None, "user_version", |r| r.get(0))
        .unwrap();
    assert_eq!(v, 7);
    drop(conn);
    // The lock was released by the failed open.
    drop(std::fs::File::open(dir.path().join("lock")).unwrap());
    let conn = rusqlite::Connection::open(&db).unwrap();
    conn.pragma_update(None, "user_version", super::index::SCHEMA_VERSION)
        .unwrap();
    drop(conn);
    drop(open(dir.path()));
}

/// A data directory of the previous schema (1: captures only) opens
/// migrated: its jobs are captures, kept as they were, and calibration
/// jobs can be added beside them.
#[test]
fn a_version_1_database_is_migrated_and_keeps_its_jobs() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("lamina.db");
    {
        let conn = rusqlite::Connection::open(&db).unwrap();
        conn.execute_batch(super::index::SCHEMA_V1).unwrap();
        conn.pragma_update(None, "application_id", 0x4c4d_4e41)
            .unwrap();
        conn.pragma_update(None, "user_version", 1).unwrap();
        conn.execute(
            "INSERT INTO jobs (id, state, label, request, created_at, progress) \
             VALUES ('old-job', 'done', 'before', '{\"pitches\": [4]}', '2026-01-01T00:00:00Z', \
             '{\"frames_done\":0,\"frames_total\":0,\"stage\":null,\"stage_done\":0,\"stage_total\":0}')",
            [],
        )
        .unwrap();
    }
    let (store, _) = open(dir.path());
    let old = store.get(&"old-job".parse().unwrap()).unwrap().unwrap();
    assert_eq!(old.kind, JobKind::Capture);
    assert_eq!(old.state, Done);
    assert_eq!(old.label.as_deref(), Some("before"));
    assert_eq!(old.request, json!({"pitches": [4]}));
    assert_eq!(old.result, None);
    let cal = store
        .create_job_of(
            JobKind::Calibration,
            Some("calibrate align"),
            &json!({"kind": "align"}),
        )
        .unwrap();
    store.transition(&cal.id, Running, None).unwrap();
    let done = store.complete(&cal.id, &json!({"id": "align-1"})).unwrap();
    assert_eq!(done.state, Done);
    assert_eq!(store.get(&cal.id).unwrap().unwrap(), done);
    assert_eq!(done.result, Some(json!({"id": "align-1"})));
    let (all, total) = store.list_of(0, 10, None, None).unwrap();
    assert_eq!((all.len(), total), (2, 2));
    let (caps, total) = store.list_of(0, 10, None, Some(JobKind::Capture)).unwrap();
    assert_eq!(total, 1);
    assert_eq!(caps[0].id, old.id);
    let (cals, total) = store
        .list_of(0, 10, Some(Done), Some(JobKind::Calibration))
        .unwrap();
    assert_eq!(total, 1);
    assert_eq!(cals[0].id, cal.id);
    drop(store);
    // And reopening a migrated database migrates nothing twice.
    let (store, _) = open(dir.path());
    assert_eq!(store.get(&cal.id).unwrap().unwrap(), done);
    let v: i64 = rusqlite::Connection::open(&db)
        .unwrap()
        .pragma_query_value(None, "user_version", |r| r.get(0))
        .unwrap();
    assert_eq!(v, super::index::SCHEMA_VERSION);
}

#[test]
fn foreign_or_damaged_databases_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("lamina.db"), vec![b'x'; 4096]).unwrap();
    let e = Store::open(dir.path(), OpenOptions::default()).unwrap_err();
    assert_eq!(e.code(), "store_corrupt", "{e}");

    let dir = tempfile::tempdir().unwrap();
    let conn = rusqlite::Connection::open(dir.path().join("lamina.db")).unwrap();
    conn.execute_batch("CREATE TABLE other (x)").unwrap();
    drop(conn);
    let e = Store::open(dir.path(), OpenOptions::default()).unwrap_err();
    assert_eq!(e.code(), "store_corrupt", "{e}");
    assert!(e.to_string().contains("not a lamina job database"), "{e}");
}

#[test]
fn the_database_is_wal_with_full_sync() {
    let dir = tempfile::tempdir().unwrap();
    let (store, _) = open(dir.path());
    {
        let conn = store.conn();
        let mode: String = conn
            .pragma_query_value(None, "journal_mode", |r| r.get(0))
            .unwrap();
        let sync: i64 = conn
            .pragma_query_value(None, "synchronous", |r| r.get(0))
            .unwrap();
        let fk: i64 = conn
            .pragma_query_value(None, "foreign_keys", |r| r.get(0))
            .unwrap();
        assert_eq!((mode.as_str(), sync, fk), ("wal", 2, 1), "2 is FULL");
    }
    drop(store);
    // WAL is a property of the file: a fresh connection sees it.
    let conn = rusqlite::Connection::open(dir.path().join("lamina.db")).unwrap();
    let mode: String = conn
        .pragma_query_value(None, "journal_mode", |r| r.get(0))
        .unwrap();
    assert_eq!(mode, "wal");
}

#[test]
fn the_store_is_shared_between_threads() {
    fn assert_send_sync<T: Send + Sync>() {}
    assert_send_sync::<Store>();
    let dir = tempfile::tempdir().unwrap();
    let (store, _) = open(dir.path());
    let store = Arc::new(store);
    let handles: Vec<_> = (0..4)
        .map(|t| {
            let store = Arc::clone(&store);
            std::thread::spawn(move || {
                let id = store
                    .create_job(Some(&format!("t{t}")), &json!({}))
                    .unwrap()
                    .id;
                let seqs: Vec<u64> = (0..25)
                    .map(|i| store.append_event(&id, "tick", &json!(i)).unwrap().seq)
                    .collect();
                assert!(seqs.windows(2).all(|w| w[0] < w[1]));
                (id, seqs)
            })
        })
        .collect();
    let mut all = Vec::new();
    for h in handles {
        let (id, seqs) = h.join().unwrap();
        assert_eq!(all_events(&store, &id).len(), 26);
        all.extend(seqs);
    }
    all.sort();
    all.dedup();
    assert_eq!(all.len(), 100);
    assert_eq!(store.counts_by_state().unwrap()[&Queued], 4);
}

const CRASH_ENV: &str = "LAMINA_STORE_TEST_CRASH_DIR";

/// Not a test by itself: the body of the child process that
/// [`a_killed_writer_loses_nothing_committed`] kills. Without the variable it
/// does nothing.
#[test]
fn crash_child() {
    let Some(dir) = std::env::var_os(CRASH_ENV) else {
        return;
    };
    let (store, _) = open(Path::new(&dir));
    let job = job_in(&store, Running);
    std::fs::create_dir_all(store.capture_dir(&job.id)).unwrap();
    println!("CHILD-RUNNING {}", job.id);
    let start = std::time::Instant::now();
    // Bounded, in case the parent dies without killing us.
    while start.elapsed() < std::time::Duration::from_secs(60) {
        let id = store
            .create_job(None, &json!({"big": "x".repeat(2000)}))
            .unwrap()
            .id;
        store.append_event(&id, "tick", &json!({})).unwrap();
        // Printed only after both commits returned.
        println!("CHILD-COMMITTED {id}");
    }
}

#[test]
fn a_killed_writer_loses_nothing_committed() {
    let dir = tempfile::tempdir().unwrap();
    let mut child = std::process::Command::new(std::env::current_exe().unwrap())
        .args([
            "store::tests::crash_child",
            "--exact",
            "--nocapture",
            "--test-threads=1",
        ])
        .env(CRASH_ENV, dir.path())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let stdout = std::io::BufReader::new(child.stdout.take().unwrap());
    let mut running = None;
    let mut committed = Vec::new();
    for line in stdout.lines() {
        let line = line.unwrap();
        // libtest may have printed `test … ... ` on the same line before ours.
        let ours = |tag: &str| line.find(tag).map(|i| line[i + tag.len()..].to_owned());
        if let Some(id) = ours("CHILD-RUNNING ") {
            running = Some(id.parse::<JobId>().unwrap());
        } else if let Some(id) = ours("CHILD-COMMITTED ") {
            committed.push(id.parse::<JobId>().unwrap());
            if committed.len() == 40 {
                break;
            }
        }
    }
    child.kill().unwrap(); // SIGKILL: no destructors, no clean close
    child.wait().unwrap();
    assert_eq!(committed.len(), 40, "the child stopped early");

    // The lock died with the process; the index is intact.
    let (store, rec) = open(dir.path());
    let running = running.unwrap();
    assert_eq!(rec.interrupted, vec![running.clone()]);
    assert_eq!(store.partial_dirs().unwrap().len(), 1);
    for id in &committed {
        let job = store
            .get(id)
            .unwrap()
            .expect("a committed job survives the kill");
        assert_eq!(job.state, Queued);
        assert_eq!(all_events(&store, id).len(), 2);
    }
    let total = store.list_of(0, 0, None, None).unwrap().1;
    assert!(total >= 41, "{total}");
}

#[test]
fn a_graceful_stop_sets_the_job_aside_like_a_crash_and_requeues_if_asked() {
    let dir = tempfile::tempdir().unwrap();
    let (store, _) = open(dir.path());
    for requeue in [false, true] {
        let job = job_in(&store, Running);
        let d = store.prepare_capture_dir(&job.id).unwrap();
        std::fs::create_dir_all(&d).unwrap();
        std::fs::write(d.join("frame-000.tiff"), b"frame").unwrap();
        let err = JobError::new("interrupted", "the daemon was stopped");
        let now = store.interrupt(&job.id, err, requeue).unwrap();
        assert_eq!(now.state, if requeue { Queued } else { Interrupted });
        assert!(!store.capture_dir(&job.id).exists());
        let aside = dir.path().join(format!("captures/.partial/{}-1", job.id));
        assert_eq!(
            std::fs::read(aside.join("frame-000.tiff")).unwrap(),
            b"frame"
        );
        let states: Vec<_> = all_events(&store, &job.id)
            .iter()
            .filter(|e| e.kind == "state")
            .map(|e| e.data["state"].as_str().unwrap().to_owned())
            .collect();
        let mut want = vec!["queued", "running", "interrupted"];
        if requeue {
            want.push("queued");
        }
        assert_eq!(states, want);
    }
}

#[test]
fn a_transition_from_a_state_the_job_has_left_changes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let (store, _) = open(dir.path());
    let job = store.create_job(None, &json!({})).unwrap();
    // The rig thread took it first: a cancel meant for a queued job fails
    // and the job stays running.
    store
        .transition_from(&job.id, Queued, Running, None)
        .unwrap();
    let e = store
        .transition_from(&job.id, Queued, Cancelled, None)
        .unwrap_err();
    assert!(
        matches!(
            e,
            StoreError::InvalidTransition {
                from: Running,
                to: Cancelled
            }
        ),
        "{e:?}"
    );
    assert_eq!(store.get(&job.id).unwrap().unwrap().state, Running);
}

#[test]
fn an_emptied_index_next_to_captures_is_refused_and_an_empty_new_one_is_not() {
    let dir = tempfile::tempdir().unwrap();
    let (store, _) = open(dir.path());
    let job = store.create_job(None, &json!({})).unwrap();
    std::fs::create_dir_all(store.capture_dir(&job.id)).unwrap();
    drop(store);
    let db = dir.path().join("lamina.db");
    for extra in ["lamina.db-wal", "lamina.db-shm"] {
        let _ = std::fs::remove_file(dir.path().join(extra));
    }
    std::fs::write(&db, b"").unwrap();
    let e = Store::open(dir.path(), OpenOptions::default()).unwrap_err();
    assert_eq!(e.code(), "store_corrupt");
    assert!(e.to_string().contains("empty (0 bytes)"), "{e}");
    assert!(e.to_string().contains("1 capture directory"), "{e}");
    assert_eq!(std::fs::metadata(&db).unwrap().len(), 0, "left as it was");
    // No capture: a 0-byte index is one whose creation was cut short.
    let fresh = tempfile::tempdir().unwrap();
    std::fs::write(fresh.path().join("lamina.db"), b"").unwrap();
    let (store, _) = open(fresh.path());
    assert!(store.create_job(None, &json!({})).is_ok());
}

fn tiles(n: u32) -> Vec<NewTile> {
    (0..n)
        .map(|i| NewTile {
            index: i,
            grid: [i % 3, i / 3],
            planned_mm: [f64::from(i % 3) * 8.5, f64::from(i / 3) * 6.8],
        })
        .collect()
}

/// A scan and its whole plan are one transaction: the scan job and a
/// `pending` row per tile exist together, with the plan in the request.
#[test]
fn a_scan_is_stored_with_its_whole_plan_before_anything_moves() {
    let dir = tempfile::tempdir().unwrap();
    let (store, _) = open(dir.path());
    let plan = json!({"grid": [3, 3]});
    let scan = store
        .create_scan(
            Some("north corner"),
            &json!({"overlap": 0.15}),
            &plan,
            &tiles(9),
        )
        .unwrap();
    assert_eq!(scan.kind, JobKind::Scan);
    assert_eq!(scan.state, Queued);
    assert_eq!(scan.request["plan"], plan);
    assert_eq!(scan.request["overlap"], 0.15);
    let journal = store.scan_tiles(&scan.id).unwrap();
    assert_eq!(journal.len(), 9);
    for (k, t) in journal.iter().enumerate() {
        assert_eq!(t.index, k as u32);
        assert_eq!(t.state, TileState::Pending);
        assert_eq!(
            (t.attempts, t.capture_id.as_ref(), t.measured_mm),
            (0, None, None)
        );
    }
    assert_eq!(journal[4].grid, [1, 1]);
    assert_eq!(journal[4].planned_mm, [8.5, 6.8]);
    // A plan with a duplicate tile is refused whole: no scan job is left.
    let mut bad = tiles(3);
    bad[2].index = 1;
    assert!(store.create_scan(None, &json!({}), &plan, &bad).is_err());
    let (scans, total) = store.list_of(0, 10, None, Some(JobKind::Scan)).unwrap();
    assert_eq!((scans.len(), total), (1, 1));
}

/// Each tile goes pending → moving → capturing → captured → solved, one
/// committed step (and one `tile` event) at a time; a step from the wrong
/// state is refused and changes nothing, so a captured tile cannot be taken
/// again by mistake; an interrupted one goes back to pending and its next
/// capture is a new attempt.
#[test]
fn tiles_advance_one_journalled_step_at_a_time() {
    let dir = tempfile::tempdir().unwrap();
    let (store, _) = open(dir.path());
    let scan = store
        .create_scan(None, &json!({}), &json!({}), &tiles(2))
        .unwrap();
    let capture = store.create_job(None, &json!({})).unwrap();
    use TileState as T;
    let step = |index, from, to, change| store.advance_tile(&scan.id, index, from, to, change);
    step(0, T::Pending, T::Moving, TileChange::default()).unwrap();
    let t = step(
        0,
        T::Moving,
        T::Capturing,
        TileChange {
            capture_id: Some(capture.id.clone()),
            measured_mm: Some([0.004, -0.002]),
        },
    )
    .unwrap();
    assert_eq!((t.state, t.attempts), (T::Capturing, 1));
    assert_eq!(t.capture_id.as_ref(), Some(&capture.id));
    assert_eq!(t.measured_mm, Some([0.004, -0.002]));
    let t = step(0, T::Capturing, T::Captured, TileChange::default()).unwrap();
    // What was recorded before stays.
    assert_eq!(t.capture_id.as_ref(), Some(&capture.id));
    assert_eq!(t.measured_mm, Some([0.004, -0.002]));
    // Captured is never captured again, nor sent back to pending.
    for (from, to) in [
        (T::Captured, T::Capturing),
        (T::Captured, T::Pending),
        (T::Moving, T::Capturing),
    ] {
        let before = store.scan_tiles(&scan.id).unwrap();
        let e = step(0, from, to, TileChange::default()).unwrap_err();
        assert_eq!(e.code(), "job_invalid_tile_step", "{from} → {to}: {e}");
        assert_eq!(store.scan_tiles(&scan.id).unwrap(), before);
    }
    step(0, T::Captured, T::Solved, TileChange::default()).unwrap();
    // Tile 1: interrupted while capturing, back to pending, then a second
    // attempt.
    step(1, T::Pending, T::Moving, TileChange::default()).unwrap();
    step(1, T::Moving, T::Capturing, TileChange::default()).unwrap();
    step(1, T::Capturing, T::Pending, TileChange::default()).unwrap();
    step(1, T::Pending, T::Moving, TileChange::default()).unwrap();
    let t = step(1, T::Moving, T::Capturing, TileChange::default()).unwrap();
    assert_eq!(t.attempts, 2);
    assert_eq!(
        step(7, T::Pending, T::Moving, TileChange::default())
            .unwrap_err()
            .code(),
        "job_no_such_tile"
    );
    // The log: one `tile` event per step, in order, after the scan's
    // `queued`.
    let events: Vec<(u64, String)> = all_events(&store, &scan.id)
        .into_iter()
        .filter(|e| e.kind == "tile")
        .map(|e| {
            (
                e.data["index"].as_u64().unwrap(),
                e.data["state"].as_str().unwrap().to_string(),
            )
        })
        .collect();
    let expected: Vec<(u64, &str)> = vec![
        (0, "moving"),
        (0, "capturing"),
        (0, "captured"),
        (0, "solved"),
        (1, "moving"),
        (1, "capturing"),
        (1, "pending"),
        (1, "moving"),
        (1, "capturing"),
    ];
    assert_eq!(
        events,
        expected
            .into_iter()
            .map(|(i, s)| (i, s.to_string()))
            .collect::<Vec<_>>()
    );
}

/// A data directory of schema 2 opens migrated to 3: `jobs` is rebuilt
/// with its rows, ids, order and events as they were, and scans can be
/// stored beside them; new jobs continue the old numbering.
#[test]
fn a_version_2_database_is_migrated_to_scans_and_keeps_its_jobs_and_events() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("lamina.db");
    {
        let conn = rusqlite::Connection::open(&db).unwrap();
        conn.execute_batch(super::index::SCHEMA_V1).unwrap();
        conn.execute_batch(super::index::SCHEMA_V2).unwrap();
        conn.pragma_update(None, "application_id", 0x4c4d_4e41)
            .unwrap();
        conn.pragma_update(None, "user_version", 2).unwrap();
        let progress =
            r#"{"frames_done":54,"frames_total":54,"stage":null,"stage_done":0,"stage_total":0}"#;
        for (id, state, kind) in [
            ("cap-1", "done", "capture"),
            ("cal-1", "failed", "calibration"),
        ] {
            conn.execute(
                "INSERT INTO jobs (id, state, request, created_at, progress, kind) \
                 VALUES (?1, ?2, '{}', '2026-01-01T00:00:00.000Z', ?3, ?4)",
                rusqlite::params![id, state, progress, kind],
            )
            .unwrap();
            conn.execute(
                "INSERT INTO events (job, kind, data, at) VALUES (?1, 'state', ?2, '2026-01-01T00:00:00.000Z')",
                rusqlite::params![id, format!(r#"{{"state":"{state}"}}"#)],
            )
            .unwrap();
        }
    }
    let (store, _) = open(dir.path());
    let cap = store.get(&"cap-1".parse().unwrap()).unwrap().unwrap();
    assert_eq!(
        (cap.state, cap.kind, cap.progress.frames_done),
        (Done, JobKind::Capture, 54)
    );
    let cal = store.get(&"cal-1".parse().unwrap()).unwrap().unwrap();
    assert_eq!((cal.state, cal.kind), (Failed, JobKind::Calibration));
    assert_eq!(
        all_events(&store, &cal.id)[0].data,
        json!({"state": "failed"})
    );
    let scan = store
        .create_scan(None, &json!({}), &json!({}), &tiles(1))
        .unwrap();
    store.transition(&scan.id, Running, None).unwrap();
    store.transition(&scan.id, Paused, None).unwrap();
    let (all, _) = store.list_of(0, 10, None, None).unwrap();
    assert_eq!(
        ids(&all),
        vec![scan.id.clone(), cal.id.clone(), cap.id.clone()]
    );
    drop(store);
    let conn = rusqlite::Connection::open(&db).unwrap();
    let v: i64 = conn
        .pragma_query_value(None, "user_version", |r| r.get(0))
        .unwrap();
    assert_eq!(v, 3);
    let dangling: i64 = conn
        .query_row("SELECT COUNT(*) FROM pragma_foreign_key_check", [], |r| {
            r.get(0)
        })
        .unwrap();
    assert_eq!(dangling, 0);
    // The old CHECKs are gone: a scan job and a paused state are stored.
    let paused: i64 = conn
        .query_row(
            "SELECT COUNT(*) FROM jobs WHERE kind = 'scan' AND state = 'paused'",
            [],
            |r| r.get(0),
        )
        .unwrap();
    assert_eq!(paused, 1);
}
