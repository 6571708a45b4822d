"""eha_hil.memo.Memo: bounded, shared by threads, and never keeps what it cannot key."""

import threading

from eha_hil.memo import Memo


def test_memo_keeps_the_newest_and_makes_each_key_once_while_kept():
    memo: Memo[str] = Memo(2)
    made = []

    def make(k):
        made.append(k)
        return f"v{k}"

    assert [memo.get(k, lambda k=k: make(k)) for k in (1, 2, 1, 3, 1)] == \
        ["v1", "v2", "v1", "v3", "v1"]
    assert made == [1, 2, 3, 1]       # 1 dropped as the oldest when 3 came, made again
    assert len(memo) == 2
    assert memo.get([1], lambda: "unkeyed") == "unkeyed" and len(memo) == 2


def test_memo_shared_by_threads_evicting_at_once():
    memo: Memo[int] = Memo(8)
    errors = []

    def work(seed):
        try:
            for i in range(3000):
                k = (i * 7 + seed) % 50
                assert memo.get(k, lambda k=k: k * k) == k * k
        except Exception as err:   # noqa: BLE001 (reported below)
            errors.append(err)

    threads = [threading.Thread(target=work, args=(s,)) for s in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert errors == [] and len(memo) <= 8
