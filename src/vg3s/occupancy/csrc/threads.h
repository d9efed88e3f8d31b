// Shared by the vg3s CPU kernels: run body(t) for t = 0 .. nthreads - 1 on plain std::threads (the caller
// passes torch.get_num_threads(); thread 0 is the calling thread).
#pragma once

#include <thread>
#include <vector>

namespace vg3s {

template <typename F>
void run_threads(int nthreads, const F& body) {
  if (nthreads <= 1) {
    body(0);
    return;
  }
  std::vector<std::thread> pool;
  pool.reserve(nthreads - 1);
  for (int t = 1; t < nthreads; ++t) pool.emplace_back(body, t);
  body(0);
  for (auto& th : pool) th.join();
}

}  // namespace vg3s
