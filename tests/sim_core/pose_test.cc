// Placeholder until the tests land.
#include <gtest/gtest.h>
TEST(Placeholder, Builds) { SUCCEED(); }
